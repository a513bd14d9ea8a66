import sys
from pathlib import Path

import pytest
import torch

# Test helper modules (toy problems) import as top-level modules.
sys.path.insert(0, str(Path(__file__).parent))

# The test networks are tiny: one thread is faster than two, and immune to a busy machine.
torch.set_num_threads(1)


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread():
    """Keep this process on one torch thread. A comparison, study or probe run in this
    process sets torch's threads to its share of the cores (`--threads`, by default all of
    them for one job): two on a 2-core machine, beside the other test worker, for that test
    and every later one in this worker, and the tiny networks then train several times
    slower. The processes the tests start choose their own."""
    mp = pytest.MonkeyPatch()
    mp.setattr(torch, "set_num_threads", lambda threads: None)
    yield
    mp.undo()


@pytest.fixture(scope="session")
def private_col_arm_cache(tmp_path_factory):
    """Col Arm's path cache (the folder) built in a fresh test folder, as a first-time user's
    would be, not in the user's cache folder; shared by the session's tests."""
    from sidechannel.problems import col_arm

    folder = tmp_path_factory.mktemp("col_arm_cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("SIDECHANNEL_CACHE_DIR", str(folder))
    col_arm._MEMO.clear()
    yield folder
    col_arm._MEMO.clear()
    mp.undo()


# The modules whose tests start processes or train the longest, most CPU first (measured
# module by module on a loaded 2-core EPYC; their single longest tests are 9 to 18 s of
# CPU there): run first, and handed out one test at a time (the Makefile's
# --maxschedchunk 1), the two workers finish together instead of one running the last
# long tests alone for minutes. Paths below tests/.
FIRST = (
    "core/test_train.py",
    "experiments/test_tune.py",
    "data/test_import.py",
    "experiments/test_compare.py",
    "experiments/test_signals.py",
    "problems/test_problems_simulation.py",
    "data/test_data.py",
    "deploy/test_export.py",
    "core/test_robust.py",
)
TESTS = Path(__file__).parent
_STALE = [path for path in FIRST if not (TESTS / path).is_file()]
assert not _STALE, f"conftest.FIRST names test modules that do not exist: {_STALE}"


def pytest_collection_modifyitems(config, items):
    """The heavy modules first (FIRST); `slow` tests run only when asked for (`-m slow`),
    as the marker's description says."""
    rank = {name: i for i, name in enumerate(FIRST)}

    def heavy_first(item) -> int:
        path = item.path.relative_to(TESTS).as_posix() if item.path.is_relative_to(TESTS) else item.path.name
        return rank.get(path, len(FIRST))

    items.sort(key=heavy_first)  # stable: each module keeps its order
    if "slow" in (config.getoption("markexpr") or ""):
        return
    skip = pytest.mark.skip(reason="slow: run with -m slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
