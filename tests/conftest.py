import sys
from pathlib import Path

import pytest
import torch

# Test helper modules (toy problems) import as top-level modules.
sys.path.insert(0, str(Path(__file__).parent))

# The test networks are tiny: one thread is faster than two, and immune to a busy machine.
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def private_col_arm_cache(tmp_path_factory):
    """Col Arm's path cache built in a test folder, not in the user's cache folder."""
    from sidechannel.problems import col_arm

    mp = pytest.MonkeyPatch()
    mp.setenv("SIDECHANNEL_CACHE_DIR", str(tmp_path_factory.mktemp("col_arm_cache")))
    col_arm._MEMO.clear()
    yield
    col_arm._MEMO.clear()
    mp.undo()


# The modules whose tests start processes or train the longest, most CPU first (measured
# on the 2-core Skylake Xeon): run first, and handed out one test at a time (the Makefile's
# --maxschedchunk 1), the two workers finish together instead of one running the last
# long tests alone for minutes.
FIRST = ("test_tune.py", "test_train.py", "test_compare.py", "test_robust.py", "test_import.py", "test_export.py")


def pytest_collection_modifyitems(config, items):
    """The heavy modules first (FIRST); `slow` tests run only when asked for (`-m slow`),
    as the marker's description says."""
    rank = {name: i for i, name in enumerate(FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(FIRST)))  # stable: each module keeps its order
    if "slow" in (config.getoption("markexpr") or ""):
        return
    skip = pytest.mark.skip(reason="slow: run with -m slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
