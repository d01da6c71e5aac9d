"""package.xml declares every runtime dependency of setup.py: as a rosdep key where one exists
(python3-<name>), else named in its comment on the PyPI-only dependencies."""
import ast
import re
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: setup.py names whose rosdep key has another name
ROSDEP_NAME = {'pyyaml': 'python3-yaml'}


def install_requires():
    tree = ast.parse((ROOT / 'setup.py').read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.keyword) and node.arg == 'install_requires':
            return [re.split(r'[<>=!~ \[]', ast.literal_eval(e))[0].lower() for e in node.value.elts]
    raise AssertionError('setup.py has no install_requires')


def test_every_runtime_dependency_is_declared():
    text = (ROOT / 'package.xml').read_text()
    root = ET.fromstring(text)
    assert root.tag == 'package' and root.get('format') == '3'
    declared = {e.text for e in root.iter('exec_depend')}
    comments = ' '.join(re.findall(r'<!--(.*?)-->', text, re.S)).lower()
    missing = []
    for name in install_requires():
        key = ROSDEP_NAME.get(name, f'python3-{name}')
        if key not in declared and not re.search(rf'\b{re.escape(name)}\b', comments):
            missing.append(name)
    assert not missing, f'not in package.xml (as {", ".join("python3-" + m for m in missing)} or in the comment)'
    assert {'rclpy', 'ament_index_python', 'python3-numba'} <= declared
