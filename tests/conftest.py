import jax
import pytest

import hybrid_ppl

hybrid_ppl.enable_x64()


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop every compiled XLA program after each test module. One process compiling the whole
    suite's programs (hundreds) exhausted the kernel's memory-map limit (vm.max_map_count) on
    the CI machine: LLVM then fails with "Cannot allocate memory" although RAM is free."""
    yield
    jax.clear_caches()
