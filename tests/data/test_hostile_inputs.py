"""Hostile inputs (issue 21, items 4, 5 and 8): arrays and .npy/.npz files for `import`,
dataset files whose metadata or layout is forged, sizes past `sidechannel.limits`, and
plugins that misbehave at import. Each is one line on stderr and exit status 2 (or, for a
plugin, one line and the command goes on), and nothing is written: every file is built
here, under the test's temporary folder."""

from __future__ import annotations

import json
import os
import shutil
import sys
from importlib.metadata import EntryPoint
from pathlib import Path

import h5py
import numpy as np
import pytest
from runners import in_process

from sidechannel import limits, plugins
from sidechannel.data import import_arrays, save_batch
from sidechannel.errors import UserError
from sidechannel.models import build_model, list_models
from sidechannel.models import registry as model_registry
from sidechannel.models.spec import parse_spec
from sidechannel.problems import Batch, get_problem, list_problems
from sidechannel.problems import base as problem_base


def one_line(err: str, *fragments: str) -> None:
    assert err.startswith("error: ") and err.count("\n") == 1, err
    for fragment in fragments:
        assert fragment in err, (fragment, err)


N = 40


def arrays(seed: int = 0):
    rng = np.random.default_rng(seed)
    main = (rng.random((N, 8, 8)) < 0.5).astype(np.uint8)
    return main, rng.random((N, 2)), rng.integers(0, 2, N)


def npy(folder: Path, **replace) -> list[str]:
    """The three arrays (some replaced) as .npy files, and the arguments naming them."""
    main, side, target = arrays()
    given = {"main": main, "side": side, "target": target, **replace}
    args = []
    for key, a in given.items():
        if not isinstance(a, Path):
            np.save(folder / f"{key}.npy", a, allow_pickle=a.dtype.hasobject)
            a = folder / f"{key}.npy"
        args += [f"--{key}", str(a)]
    return args


def forged_npy(path: Path, shape: tuple, dtype: str = "|u1", payload: int = 100, sparse: int | None = None) -> Path:
    """A .npy file whose header claims `shape`; `payload` bytes of data follow, or it is
    extended (a sparse file, no disk used) to `sparse` bytes in all."""
    header = repr({"descr": dtype, "fortran_order": False, "shape": shape}).encode()
    header += b" " * ((64 - (10 + len(header) + 1) % 64) % 64) + b"\n"
    with open(path, "wb") as f:
        f.write(np.lib.format.MAGIC_PREFIX + b"\x01\x00" + len(header).to_bytes(2, "little") + header + b"\0" * payload)
        if sparse is not None:
            f.truncate(sparse)
    return path


# --- import: arrays, sizes, names -------------------------------------------------------


def _import_case(kind: str, folder: Path) -> tuple[list[str], list[str]]:
    """The arguments of one hostile import, and fragments its one line must hold."""
    main, side, target = arrays()
    cls = ["--task", "classification", "--name", "mine"]
    reg = ["--task", "regression", "--name", "mine"]
    if kind == "classes":
        return npy(folder) + cls + ["--classes", str(10**12)], ["--classes must be a whole number >= 2 and <= 65,536, got 1000000000000"]
    if kind == "huge label":
        return npy(folder, target=np.where(target > 0, 10**12, 0)) + cls, ["target[", "= 1000000000000 is above the largest label"]
    if kind == "float label":  # 1e300 as int64 is an invalid cast (a RuntimeWarning before)
        return npy(folder, target=np.where(target > 0, 1e300, 0.0)) + cls, ["= 1e+300 is above the largest label"]
    if kind == "uint64 label":  # above 2^63 it wrapped to a negative int64
        big = np.where(target > 0, np.uint64(2**63 + 5), np.uint64(0))
        return npy(folder, target=big) + cls, ["= 9223372036854775813 is above the largest label"]
    if kind == "side overflow":
        return npy(folder, side=np.full((N, 2), 1e300)) + cls, ["side[0, 0] = 1e+300 is beyond", "MAX_VALUE"]
    if kind == "target overflow":
        return npy(folder, target=np.linspace(0, 1e300, N)) + reg, ["is beyond ±1.7e+38", "fit a float32"]
    if kind == "range overflow":
        return npy(folder) + cls + ["--side-range", "-1e300,1e300"], ["--side-range '-1e300,1e300' must lie within"]
    if kind == "upper-case id":
        return npy(folder) + ["--task", "classification", "--name", "2D-BLOCK"], ["taken by the registered problem 2d-block-v1"]
    if kind == "other version":
        return npy(folder) + ["--task", "classification", "--name", "2d-Block-v9"], ["taken by the registered problem 2d-block-v1"]
    if kind == "long name":
        return npy(folder) + ["--task", "classification", "--name", "a" * 5000], ["(5,000 characters) is longer than 64", "MAX_NAME"]
    if kind == "bad spec":
        return npy(folder) + cls + ["--spec", "C3/50-Q7"], ["bad layer token 'Q7'"]
    if kind == "huge spec":
        return npy(folder) + cls + ["--spec", "F" + "9" * 900], ["has a size of 900 digits above 1,000,000"]
    if kind == "object npy":
        return npy(folder, main=np.array([{"a": 1}] * N, dtype=object)) + cls, ["holds Python objects (dtype object)"]
    if kind == "object npz":
        np.savez(folder / "a.npz", main=np.array([{"a": 1}] * N, dtype=object), side=side, target=target)
        return ["--npz", str(folder / "a.npz"), *cls], ["a.npz (array main): holds Python objects"]
    if kind == "absurd npy":
        path = forged_npy(folder / "absurd.npy", (10**12, 8, 8))
        return npy(folder, main=path) + cls, ["header claims shape (1000000000000, 8, 8)", "holds 100 after the header"]
    if kind == "absurd npz":
        path = forged_npy(folder / "absurd.npy", (10**12, 8, 8))
        npy(folder)
        import zipfile

        with zipfile.ZipFile(folder / "a.npz", "w") as z:
            z.write(path, "main.npy")
            z.write(folder / "side.npy", "side.npy")
            z.write(folder / "target.npy", "target.npy")
        return ["--npz", str(folder / "a.npz"), *cls], ["(array main): its header claims shape (1000000000000, 8, 8)"]
    if kind == "huge grid":  # a sparse file: real bytes for every cell, none on disk
        path = forged_npy(folder / "big.npy", (N, 5000, 5000), payload=0, sparse=N * 5000 * 5000 + 128)
        return npy(folder, main=path) + cls, ["main has grids of 5000x5000 cells", "MAX_GRID_CELLS"]
    if kind == "wide side":
        return npy(folder, side=np.zeros((N, limits.MAX_SIDE_DIM + 1), np.float32)) + cls, ["side has 65,537 entries a row"]
    if kind == "non-utf8 path":
        return npy(folder, main=Path(os.fsdecode(str(folder).encode() + b"/\xff.npy"))) + cls, ["\\xff.npy' is not valid UTF-8"]
    raise AssertionError(kind)


IMPORT_CASES = [
    "classes",
    "huge label",
    "float label",
    "uint64 label",
    "side overflow",
    "target overflow",
    "range overflow",
    "upper-case id",
    "other version",
    "long name",
    "bad spec",
    "huge spec",
    "object npy",
    "object npz",
    "absurd npy",
    "absurd npz",
    "huge grid",
    "wide side",
    "non-utf8 path",
]


@pytest.mark.parametrize("kind", IMPORT_CASES)
def test_a_hostile_import_is_one_line_and_writes_nothing(tmp_path, monkeypatch, capsys, kind):
    args, fragments = _import_case(kind, tmp_path)
    out = tmp_path / "sub" / "out.h5"
    code, _, err = in_process(monkeypatch, capsys, "import", *args, "--out", out)
    assert code == 2
    one_line(err, *fragments)  # one line: no RuntimeWarning printed beside it
    assert "Warning" not in err
    assert not out.parent.exists()


def test_an_import_larger_than_memory_is_refused_before_the_work(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("sidechannel.data.arrays.available_memory", lambda: 10_000)  # 10 kB free
    code, _, err = in_process(
        monkeypatch, capsys, "import", *npy(tmp_path), "--task", "classification", "--name", "m", "--out", tmp_path / "o" / "x.h5"
    )
    assert code == 2
    # 40 rows of 64 cells: 2 x 64 + 8 + 2 x 8 + 16 = 168 bytes each, 6,720 in all, against half of 10,000.
    one_line(err, "import: 40 examples of 64 cells need", "more than half of the")
    assert not (tmp_path / "o").exists()


def test_a_numeric_warning_inside_the_checks_is_the_one_line(tmp_path, monkeypatch):
    # The explicit checks above leave no cast that overflows; behind them, import_arrays
    # turns any numeric warning into its error. A check that overflows stands in here.
    import sidechannel.data.arrays as arrays_module

    def overflowing(*args, **kw):
        return np.array([1e300]).astype(np.float32)  # RuntimeWarning: overflow encountered in cast

    monkeypatch.setattr(arrays_module, "from_arrays", overflowing)
    main, side, target = arrays()
    with pytest.raises(UserError, match=r"do not convert to the dataset's types \(overflow encountered in cast\)"):
        import_arrays(tmp_path / "x.h5", main, side, target, name="x", task="classification")
    assert not (tmp_path / "x.h5").exists()


def test_tiny_values_are_no_overflow(tmp_path, monkeypatch, capsys):
    # The other side of the limits: 1e-300 underflows to 0 as a float32, which is fine.
    main, side, target = arrays()
    side[:, 0] = 1e-300
    out = tmp_path / "x.h5"
    code, _, err = in_process(
        monkeypatch, capsys, "import", *npy(tmp_path, side=side), "--task", "classification", "--name", "m", "--out", out
    )
    assert code == 0 and err == "", err
    with h5py.File(out, "r") as f:
        assert (f["side"][:, 0] == 0).all() and np.allclose(f["side"][:, 1], side[:, 1].astype(np.float32))


# --- dataset files: the problem attribute, the other attributes, the layout ------------


@pytest.fixture(scope="module")
def good_file(tmp_path_factory) -> Path:
    """A small valid imported file (the hostile ones are copies of it, edited)."""
    folder = tmp_path_factory.mktemp("good")
    main, side, target = arrays()
    path = folder / "good.h5"
    import_arrays(path, main, side, target, name="mine", task="classification")
    return path


def _description(path: Path) -> dict:
    with h5py.File(path, "r") as f:
        return json.loads(f.attrs["problem"])


def _edit(kind: str, f: h5py.File, folder: Path, desc: dict) -> list[str]:
    """Make the file hostile in one way; the fragments its one line must hold."""

    def describe(**changes):
        f.attrs["problem"] = json.dumps({**desc, **changes})

    if kind == "deep json":
        f.attrs["problem"] = "[" * 100_000 + "]" * 100_000
        return ["problem attribute is JSON nested 100,000 deep", "MAX_JSON_DEPTH"]
    if kind == "huge integer":
        f.attrs["problem"] = '{"kind": "imported", "grid_shape": [' + "9" * 5000 + "]}"
        return ["integer of 5,000 digits", "MAX_JSON_DIGITS"]
    if kind == "huge attribute":
        f.attrs["problem"] = json.dumps({**desc, "pad": "x" * (limits.MAX_ATTRIBUTE_BYTES + 1)})
        return ["the problem attribute holds", "characters, more than the 8,388,608 it may"]
    if kind == "not json":
        f.attrs["problem"] = "{kind: imported"
        return ["problem attribute is not valid JSON"]
    if kind == "array attribute":
        f.attrs["problem"] = np.arange(5)
        return ["the problem attribute must be a string, got an array of shape (5,)"]
    if kind == "huge grid":
        describe(grid_shape=[10**12, 8])
        return ["grid_shape (1000000000000, 8) is larger than sidechannel allows"]
    if kind == "grid not a list":
        describe(grid_shape=5)
        return ["grid_shape must be a JSON list, got 5"]
    if kind == "bool side_dim":
        describe(side_dim=True)
        return ["side_dim True must be an integer from 1 to 65,536"]
    if kind == "task a list":
        describe(task=[1])
        return ["task [1] must be classification or regression"]
    if kind == "absurd classes":
        describe(num_classes=10**12)
        return ["num_classes 1,000,000,000,000 must be from 2 to 65,536"]
    if kind == "absurd spec":
        describe(spec="F100000000")
        return ["spec 'F100000000' has a size 100000000 above 1,000,000"]
    if kind == "infinite range":
        describe(target_range=[0, 1e999])
        return ["target_range must be 2 finite numbers"]
    if kind == "huge side range":  # finite as a float64, beyond float32
        describe(side_range=[[0, 0], [1e39, 1]])
        return ["side_range high must be 2 finite numbers"]
    if kind == "measured junk":
        describe(measured=["everything"])
        return ["measured ('everything',) must list some of"]
    if kind == "registered id":
        describe(id="2D-BLOCK-V1")
        f.attrs["problem_id"] = "2D-BLOCK-V1"
        return ["name '2D-BLOCK-V1' is the registered problem 2d-block-v1's"]
    if kind == "format_version text":
        f.attrs["format_version"] = "abc"
        return ["the format_version attribute must be an integer, got str 'abc'"]
    if kind == "format_version fraction":
        f.attrs["format_version"] = 0.5
        return ["the format_version attribute must be an integer"]
    if kind == "format_version zero":
        f.attrs["format_version"] = 0
        return ["format_version 0 is not a format version"]
    if kind == "complete array":
        f.attrs["complete"] = np.arange(3)
        return ["incomplete file"]
    if kind == "n text":
        f.attrs["n"] = "abc"
        return ["the n attribute must be an integer"]
    if kind == "external link":
        with h5py.File(folder / "other.h5", "w") as g:
            g.create_dataset("x", data=np.zeros((N, 2), np.float32))
        del f["side"]
        f["side"] = h5py.ExternalLink(str(folder / "other.h5"), "x")
        return ["'side' is an external link to another file"]
    if kind == "soft link loop":
        del f["side"]
        f["side"] = h5py.SoftLink("/side")
        return ["'side' is a SoftLink"]
    if kind == "external storage":
        (folder / "raw.bin").write_bytes(np.zeros((N, 2), np.float32).tobytes())
        del f["side"]
        f.create_dataset("side", shape=(N, 2), dtype=np.float32, external=[(str(folder / "raw.bin"), 0, h5py.h5f.UNLIMITED)])
        return ["'side' keeps its rows in external files"]
    if kind == "virtual dataset":
        with h5py.File(folder / "other.h5", "w") as g:
            g.create_dataset("x", data=np.zeros((N, 2), np.float32))
        layout = h5py.VirtualLayout(shape=(N, 2), dtype=np.float32)
        layout[:] = h5py.VirtualSource(str(folder / "other.h5"), "x", shape=(N, 2))
        del f["side"]
        f.create_virtual_dataset("side", layout)
        return ["'side' is a virtual dataset"]
    if kind == "rows not stored":  # a trillion rows declared, none written: a tiny file
        rows = 10**12
        for name, shape, dtype in (("main", (rows, 8), np.uint8), ("side", (rows, 2), np.float32), ("target", (rows,), np.int64)):
            attrs = dict(f[name].attrs)
            del f[name]
            f.create_dataset(name, shape=shape, dtype=dtype, chunks=(4096, *shape[1:]))
            f[name].attrs.update(attrs)
        f.attrs["n"] = rows
        return ["main stores 0 of its 244,140,625 chunks"]
    raise AssertionError(kind)


FILE_CASES = [
    "deep json",
    "huge integer",
    "huge attribute",
    "not json",
    "array attribute",
    "huge grid",
    "grid not a list",
    "bool side_dim",
    "task a list",
    "absurd classes",
    "absurd spec",
    "infinite range",
    "huge side range",
    "measured junk",
    "registered id",
    "format_version text",
    "format_version fraction",
    "format_version zero",
    "complete array",
    "n text",
    "external link",
    "soft link loop",
    "external storage",
    "virtual dataset",
    "rows not stored",
]


@pytest.mark.parametrize("kind", FILE_CASES)
def test_a_forged_dataset_file_is_one_line_before_any_run_folder(tmp_path, monkeypatch, capsys, good_file, kind):
    path = tmp_path / "data.h5"
    shutil.copy(good_file, path)
    with h5py.File(path, "r+") as f:
        fragments = _edit(kind, f, tmp_path, _description(good_file))
    out = tmp_path / "runs" / "run"
    code, _, err = in_process(
        monkeypatch, capsys, "train", "--data", path, "--steps", "1", "--val-size", "5", "--test-size", "5", "--no-progress", "--out", out
    )
    assert code == 2
    one_line(err, *fragments)
    assert "data.h5" in err  # the file is named
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize(
    "params, fragment",
    [
        ({"num_boxes": "x"}, "num_boxes takes a value like 6, got str 'x'"),
        ({"num_boxes": 2.5}, "num_boxes takes a value like 6, got float 2.5"),
        ({"box_size": [1]}, "box_size takes a value like [2, 6], got list [1]"),
        ({"endpoints_free": 1}, "endpoints_free takes a value like true, got int 1"),
    ],
)
def test_generator_parameters_of_a_file_have_their_defaults_types(tmp_path, monkeypatch, capsys, params, fragment):
    p = get_problem("2d-block")  # rows of zeros: the file is refused before any is read
    path = save_batch(tmp_path / "d.h5", p, Batch(np.zeros((32, 20, 20), np.uint8), np.zeros((32, 4), np.float32), np.zeros(32, np.int64)))
    with h5py.File(path, "r+") as f:
        f.attrs["params"] = json.dumps(params)
    code, _, err = in_process(
        monkeypatch,
        capsys,
        "train",
        "--data",
        path,
        "--steps",
        "1",
        "--val-size",
        "5",
        "--test-size",
        "5",
        "--no-progress",
        "--out",
        tmp_path / "r",
    )
    assert code == 2
    one_line(err, "d.h5: params attribute: 2d-block-v1's " + fragment)
    assert not (tmp_path / "r").exists()


# --- the size of a model ----------------------------------------------------------------


@pytest.mark.parametrize(
    "arch, spec, out_dim, tensor_gib",
    [
        # FC layers of 10^6 after one of 10: the third's weight is 10^12 float32 = 3,725.3 GiB.
        ("baseline", "F10-F1000000-F1000000", 2, 10**12 * 4 / 2**30),
        # 10^12 classes after F100: the output layer is 10^14 float32.
        ("baseline", "F100", 10**12, 10**14 * 4 / 2**30),
        # The kernel net's initializer probes 4096 sides through 50 x 6,000 hidden units (a
        # matrix product, not a factory): 4096 x 300,000 float32 = 4.6 GiB.
        ("kernel:hidden=6000", "C3/50-F10", 2, 4096 * 50 * 6000 * 4 / 2**30),
    ],
)
def test_a_model_past_the_size_limit_is_refused_before_allocation(arch, spec, out_dim, tensor_gib):
    with pytest.raises(UserError) as info:
        build_model(arch, main_shape=(1, 20, 20), side_dim=4, out_dim=out_dim, spec=spec)
    message = str(info.value)
    assert "would allocate more than 4 GiB" in message and "MAX_MODEL_BYTES" in message
    assert f"its next tensor alone is {tensor_gib:,.1f} GiB" in message


def test_train_with_a_huge_spec_is_one_line_and_leaves_no_folder(tmp_path, monkeypatch, capsys, good_file):
    out = tmp_path / "runs" / "run"
    code, _, err = in_process(
        monkeypatch, capsys, "train", "--data", good_file, "--spec", "F1-F1000000-F1000000", "--arch", "baseline", "--steps", "1",
        "--val-size", "5", "--test-size", "5", "--no-progress", "--out", out,
    )  # fmt: skip
    assert code == 2
    one_line(err, "would allocate more than 4 GiB")
    assert not (tmp_path / "runs").exists()


def test_spec_numbers_are_bounded_before_int():
    with pytest.raises(UserError, match="has a size of 900 digits above 1,000,000"):
        parse_spec("C3/" + "9" * 900)  # int() of 5,000 digits is a ValueError; the length limit comes first there
    with pytest.raises(UserError, match="longer than 1,000 characters"):
        parse_spec("-".join(["F10"] * 300))
    assert parse_spec("F1000000")[0].width == limits.MAX_LAYER_SIZE  # the limit itself is allowed


# --- plugins ------------------------------------------------------------------------------


@pytest.fixture
def plugin_env(tmp_path, monkeypatch):
    """A folder on sys.path for plugin modules, fake entry points, and the registries and
    the failure list put back afterwards. Returns install(group, {name: value}, {module: source})."""
    monkeypatch.syspath_prepend(str(tmp_path))
    saved = [(r, dict(r)) for r in (problem_base._REGISTRY, model_registry._REGISTRY)]
    failed = list(plugins._failed)
    monkeypatch.delenv("SIDECHANNEL_NO_PLUGINS", raising=False)
    groups: dict[str, list[EntryPoint]] = {}

    def install(group: str, eps: dict[str, str], modules: dict[str, str]) -> None:
        for module, source in modules.items():
            (tmp_path / f"{module}.py").write_text(source)
        groups[group] = [EntryPoint(name, value, group) for name, value in eps.items()]
        monkeypatch.setattr(plugins, "entry_points", lambda group: groups.get(group, []))

    yield install
    for registry, before in saved:
        registry.clear()
        registry.update(before)
    plugins._failed[:] = failed
    for name in [m for m in sys.modules if m.startswith("hostile_")]:
        del sys.modules[name]


def _load(group: str) -> list[str]:
    import sidechannel.models as models
    import sidechannel.problems as problems

    module = models if group == plugins.MODELS else problems
    return plugins.load_plugins(group, module._register_plugin)


GOOD_MODEL = """
from sidechannel.models.base import SideChannelNet
from torch import nn


class Good(SideChannelNet):
    def __init__(self, *, main_shape, side_dim, out_dim, spec):
        super().__init__(main_shape=main_shape, side_dim=side_dim, out_dim=out_dim, spec=spec)
        self.out = nn.Linear(side_dim, out_dim)

    def fuse(self, main, side):
        return self.out(side)
"""


@pytest.mark.parametrize(
    "group, eps, modules, fragment",
    [
        (plugins.PROBLEMS, {"quits": "hostile_exit"}, {"hostile_exit": "import sys\nsys.exit(3)\n"}, "SystemExit: it called sys.exit(3)"),
        (
            plugins.MODELS,
            {"ctrl-c": "hostile_kbd"},
            {"hostile_kbd": "raise KeyboardInterrupt\n"},
            "KeyboardInterrupt while it was being imported",
        ),
        (plugins.MODELS, {"typo": "hostile_typo"}, {"hostile_typo": "1/0\n"}, "ZeroDivisionError: division by zero"),
        (
            plugins.MODELS,
            {"not-a-net": "hostile_cls:Thing"},
            {"hostile_cls": "class Thing:\n    pass\n"},
            "class hostile_cls.Thing is not an architecture (a subclass of sidechannel.models.SideChannelNet)",
        ),
        (
            plugins.MODELS,
            {"plain-module": "hostile_mod:Plain"},
            {"hostile_mod": "from torch import nn\nclass Plain(nn.Module):\n    pass\n"},
            "class hostile_mod.Plain is not an architecture",
        ),
        (
            plugins.PROBLEMS,
            {"a-function": "hostile_fn:make"},
            {"hostile_fn": "def make():\n    pass\n"},
            "function hostile_fn.make is not a problem (a subclass of sidechannel.problems.Problem)",
        ),
        (
            plugins.MODELS,
            {"decorated": "hostile_deco"},
            {"hostile_deco": "from sidechannel.models import register_model\n@register_model('hostile-x')\nclass X:\n    pass\n"},
            "TypeError: class hostile_deco.X is not an architecture",
        ),
        (
            plugins.MODELS,
            {"bad name!": "hostile_name:Good"},
            {"hostile_name": GOOD_MODEL},
            "entry point name 'bad name!' is not an architecture name",
        ),
        (plugins.MODELS, {"bad-value": "not a value!"}, {}, "entry point value 'not a value!' is not `module` or `module:attribute`"),
        (
            plugins.MODELS,
            {"second-name": "sidechannel.models.baseline:Baseline"},
            {},
            "is registered already, as architecture 'baseline'; the entry point would give it a second name, 'second-name'",
        ),
        (
            plugins.MODELS,
            {"stack": "hostile_dup:Good"},
            {"hostile_dup": GOOD_MODEL},
            "architecture 'stack' is registered twice: the architecture registry already holds class sidechannel.models.stack",
        ),
        (
            # A problems plugin whose module also registers an architecture, a duplicate:
            # the line says which registry refused it (it said nothing of one before).
            plugins.PROBLEMS,
            {"both": "hostile_both"},
            {"hostile_both": GOOD_MODEL + "\nfrom sidechannel.models import register_model\nregister_model('mixin')(Good)\n"},
            "the architecture registry already holds class sidechannel.models.mixin.MixIn",
        ),
        (
            plugins.PROBLEMS,
            {"dup-problem": "hostile_dupp"},
            {
                "hostile_dupp": "from sidechannel.problems import register_problem, get_problem\nregister_problem(type(get_problem('2d-block')))\n"
            },
            "problem id '2d-block-v1' is registered twice: the problem registry already holds class",
        ),
    ],
)
def test_a_failing_plugin_is_one_line_and_the_rest_goes_on(plugin_env, monkeypatch, capsys, group, eps, modules, fragment):
    plugin_env(group, eps, modules)
    before = (list_problems(), list_models())
    assert _load(group) == []
    err = capsys.readouterr().err
    (name,) = eps
    assert err.count("\n") == 1 and err.startswith(f"sidechannel: plugin {name!r} ("), err
    assert f"group {group}) failed to load, skipped: " in err and fragment in err, err
    assert (list_problems(), list_models()) == before  # nothing of it is left registered
    code, out, err = in_process(monkeypatch, capsys, "architectures")  # and the command line still works
    assert code == 0 and "baseline" in out, err


def test_what_a_failing_plugin_registered_is_removed_again(plugin_env, capsys):
    source = """
from dataclasses import dataclass
from sidechannel.problems import register_problem
from sidechannel.problems.line_collision import Block2D


@register_problem
@dataclass(frozen=True)
class Half(Block2D):
    id = "hostile-half-v1"


raise RuntimeError("failed after registering")
"""
    plugin_env(plugins.PROBLEMS, {"half": "hostile_half"}, {"hostile_half": source})
    _load(plugins.PROBLEMS)
    assert "RuntimeError: failed after registering" in capsys.readouterr().err
    assert "hostile-half-v1" not in list_problems()


def test_a_good_plugin_beside_bad_ones_loads(plugin_env, capsys):
    plugin_env(
        plugins.MODELS,
        {"hostile-good": "hostile_good:Good", "z-exits": "hostile_exit2"},
        {"hostile_good": GOOD_MODEL, "hostile_exit2": "import sys\nsys.exit(1)\n"},
    )
    assert _load(plugins.MODELS) == ["hostile-good"]
    assert "hostile-good" in list_models() and "z-exits" in capsys.readouterr().err
    model = build_model("hostile-good", main_shape=(1, 4, 4), side_dim=3, out_dim=2, spec="F4")
    assert sum(t.numel() for t in model.parameters()) == 3 * 2 + 2
