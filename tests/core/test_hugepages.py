"""sidechannel.hugepages: the kernel's THP mode read as the kernel writes it, the variable
set only where torch will read it and the user has not chosen, and a run's summary saying
which it was."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from sidechannel import hugepages


@pytest.mark.parametrize(
    ("text", "mode"),
    [
        ("always [madvise] never\n", "madvise"),
        ("[always] madvise never\n", "always"),
        ("always madvise [never]\n", "never"),
        ("garbage\n", None),
        ("", None),
    ],
)
def test_kernel_mode_is_the_bracketed_word(tmp_path, text, mode):
    path = tmp_path / "enabled"
    path.write_text(text)
    assert hugepages.kernel_mode(path) == mode


def test_kernel_mode_without_the_file_is_none(tmp_path):
    assert hugepages.kernel_mode(tmp_path / "absent") is None


@pytest.fixture
def madvise(tmp_path, monkeypatch):
    path = tmp_path / "enabled"
    path.write_text("always [madvise] never\n")
    monkeypatch.delenv(hugepages.ENV, raising=False)
    monkeypatch.delitem(sys.modules, "torch", raising=False)  # as before torch's import
    return path


def test_request_sets_the_variable_where_the_kernel_grants_huge_pages(madvise):
    assert hugepages.request(madvise) is True
    assert hugepages.requested()


def test_request_leaves_a_kernel_that_never_grants_them(madvise):
    madvise.write_text("always madvise [never]\n")
    assert hugepages.request(madvise) is False
    assert hugepages.ENV not in os.environ and not hugepages.requested()


def test_request_keeps_the_users_choice(madvise, monkeypatch):
    monkeypatch.setenv(hugepages.ENV, "0")
    assert hugepages.request(madvise) is False
    assert not hugepages.requested()


def test_request_after_torch_is_imported_does_nothing(madvise, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", object())  # torch has read its variable already
    assert hugepages.request(madvise) is False
    assert not hugepages.requested()


def _fresh(code: str, **env) -> str:
    environ = {k: v for k, v in os.environ.items() if k != hugepages.ENV} | env
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=environ).stdout.strip()


ASK = "import os, sidechannel, torch; print(os.environ.get('THP_MEM_ALLOC_ENABLE'))"


@pytest.mark.skipif(hugepages.kernel_mode() not in ("always", "madvise"), reason="this kernel grants no huge pages on request")
def test_import_sidechannel_asks_before_torch():
    assert _fresh(ASK) == "1"
    assert _fresh(ASK, THP_MEM_ALLOC_ENABLE="0") == "0"
    assert _fresh("import os, torch, sidechannel; print(os.environ.get('THP_MEM_ALLOC_ENABLE'))") == "None"


def test_a_runs_summary_records_it(tmp_path):
    from sidechannel.config import TrainConfig
    from sidechannel.train import train

    cfg = TrainConfig(problem="2d-block", arch="mixin", steps=2, batch_size=8, train_size=16, val_size=8, test_size=8, device="cpu")
    train(cfg, tmp_path / "run")
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["huge_pages"] == hugepages.requested()
