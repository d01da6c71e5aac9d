"""Property-based: random garbage and mutated valid files either load or raise ConfigError."""
import random

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from virtual_cavity.sim.config import ConfigError, config_dir, load_scenario

SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-10 ** 12, 10 ** 12),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12))
VALUES = st.recursive(SCALARS, lambda c: st.one_of(st.lists(c, max_size=4),
                                                   st.dictionaries(st.text(max_size=8), c, max_size=4)),
                      max_leaves=12)


def _load_or_config_error(path):
    try:
        load_scenario(path)
    except ConfigError as e:
        msg = str(e)
        assert str(path) in msg or '<overrides>' in msg
        assert e.key  # names a key


@pytest.mark.slow
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(text=st.text(max_size=300))
def test_random_text(tmp_path, text):
    p = tmp_path / 'garbage.yaml'
    p.write_text(text)
    _load_or_config_error(p)


@pytest.mark.slow
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(doc=VALUES)
def test_random_yaml_documents(tmp_path, doc):
    p = tmp_path / 'doc.yaml'
    p.write_text(yaml.safe_dump(doc))
    _load_or_config_error(p)


def _paths(d, prefix=()):
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _paths(v, prefix + (k,))
    yield prefix


@pytest.mark.slow
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2 ** 32 - 1), value=VALUES, which=st.sampled_from([1, 2, 3, 4, 5, 'plant']),
       action=st.sampled_from(['replace', 'delete', 'add']))
def test_mutated_valid_files(tmp_path, seed, value, which, action):
    name = 'plant.yaml' if which == 'plant' else f'scenario{which}.yaml'
    doc = yaml.safe_load((config_dir() / name).read_text())
    paths = [p for p in _paths(doc) if p]
    rng = random.Random(seed)
    path = rng.choice(paths)
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    if action == 'replace':
        parent[path[-1]] = value
    elif action == 'delete':
        del parent[path[-1]]
    elif isinstance(parent, dict):
        parent[f'extra_{seed % 97}'] = value
    p = tmp_path / name
    p.write_text(yaml.safe_dump(doc))
    _load_or_config_error(p)
