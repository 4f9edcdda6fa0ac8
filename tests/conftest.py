import os

# The suite's time is mostly XLA compiling small programs, which run for milliseconds: LLVM's
# optimisation passes are skipped (backend level 0). Semantics are unchanged (no fast math);
# test_fit_trust.py alone went 183 -> 138 s.
flags = [os.environ.get("XLA_FLAGS", ""), "--xla_backend_optimization_level=0"]
if os.environ.get("PYTEST_XDIST_WORKER"):
    # Two workers share two cores: one XLA thread each. With XLA's default thread pool, the
    # suite on 2 workers took 42 min of CPU for 30 min of wall time (serially: 22 and 21).
    flags.append("--xla_cpu_multi_thread_eigen=false")
os.environ["XLA_FLAGS"] = " ".join(flags).strip()

import jax  # noqa: E402
import pytest  # noqa: E402

import hybrid_ppl  # noqa: E402

hybrid_ppl.enable_x64()


def pytest_collection_modifyitems(config, items):
    """Work units for pytest-xdist (``-n 2 --dist loadgroup``, set in pyproject.toml).

    One unit per test module, so a worker compiles a module's programs once and builds its
    module-scoped fixtures once; the modules that use the session fixture ``three_regimes``
    form one unit, so its NUTS run is not repeated on both workers; each notebook is a unit of
    its own. The longest units are handed out first, in this order (``--no-loadscope-reorder``
    keeps it; xdist would otherwise start with the units of most tests, which put the
    notebooks, one test each but 40-100 s, last): the notebooks, then the ``three_regimes``
    modules, then the rest in file order. A serial run (``-n 0``) only sees the reordering,
    which keeps every module together.
    """
    shared = {item.path.name for item in items if "three_regimes" in item.fixturenames}
    for item in items:
        name = item.path.name
        group = ("three_regimes" if name in shared
                 else item.nodeid if name == "test_notebooks.py" else name)
        item.add_marker(pytest.mark.xdist_group(group))
    items.sort(key=lambda item: (item.path.name != "test_notebooks.py",
                                 item.path.name not in shared))  # stable


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop every compiled XLA program after each test module. One process compiling the whole
    suite's programs (hundreds) exhausted the kernel's memory-map limit (vm.max_map_count) on
    the CI machine: LLVM then fails with "Cannot allocate memory" although RAM is free."""
    yield
    jax.clear_caches()


@pytest.fixture(scope="session")
def three_regimes():
    """Shared by tests/test_relabel.py and tests/test_selection.py, so that the two pay for one
    NUTS compilation (its results are data and survive the cache clearing above).

    A known scalar AR-HMM with K=3 regimes around -3, 0 and 3 (noise sd 0.2, sticky switching),
    8 sequences x 100 steps (4 train, 4 test), EM fits for K = 1..4 (4 restarts each), and two
    NUTS chains for K = 3 started from the EM fit and from its copy relabelled by ``PERM``
    (``fit_nuts`` relabels them to the first by default), 100 warm-up + 200 draws each. The
    sampling trees are capped at depth 2 (warm-up 10), which keeps it a valid sampler and trips
    the max-depth warning; the warnings are returned. tests/test_selection.py compares its LOO
    with K = 2 and K = 4 runs of the same settings (200 draws a chain: with 40, one NUTS seed in
    five ranked K = 4 first). Returns ``dict(truth, train, test, fits {K: FitResult}, perm,
    tree, warnings, nuts)``, ``nuts`` the settings."""
    import dataclasses
    import warnings

    import numpy as np

    from hybrid_ppl.fit import FitResult, fit_nuts
    from hybrid_ppl.fit.relabel import permute_params

    params = {"init_probs": np.ones(3) / 3, "init_weights": np.array([-3.0, 0.0, 3.0])
              .reshape(3, 1, 1), "init_cov": np.ones((3, 1, 1)),
              "trans_probs": np.full((3, 3), 0.05) + 0.85 * np.eye(3),
              "dyn_weights": np.array([[[0.5, -1.5]], [[0.5, 0.0]], [[0.5, 1.5]]]),
              "dyn_cov": np.full((3, 1, 1), 0.04)}
    truth = FitResult(spec=hybrid_ppl.ARHMM(3, 1), params=params, history=np.zeros(1))
    _, obs, _ = truth.sample(0, 100, 8)
    train, test = obs[:4], obs[4:]
    fits = {K: hybrid_ppl.ARHMM(K, 1).fit(train, num_iters=50, restarts=4, progress=False)
            for K in (1, 2, 3, 4)}
    perm = np.array([1, 2, 0])  # a 3-cycle: not its own inverse, so conventions are tested
    nuts = dict(num_warmup=100, num_samples=200, max_tree_depth=(10, 2))
    moved = dataclasses.replace(fits[3], params=permute_params(fits[3].params, perm))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tree = fit_nuts(fits[3].spec, train, init=[fits[3], moved], progress=False, **nuts)
    return dict(truth=truth, train=train, test=test, fits=fits, perm=perm, tree=tree,
                warnings=[str(w.message) for w in caught], nuts=nuts)
