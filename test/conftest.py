"""Suite-wide set-up: the compiled kernels are compiled (or loaded from their cache) once, before
any test starts node processes, so that three nodes started together do not each compile."""
import pytest


@pytest.fixture(scope='session', autouse=True)
def compiled_kernels():
    from virtual_cavity.sim.engine import compile_kernels

    compile_kernels()
