"""Col Arm: the path, the cache, the voxels and the targets against brute force."""

from __future__ import annotations

import math

import numpy as np
import pytest
from file_checks import assert_two_worker_file_equals_one_worker

from sidechannel.problems import col_arm, get_problem, list_problems
from sidechannel.problems import geometry3d as g3
from sidechannel.problems.col_arm import GRID, ORIGIN, STEPS, VOXEL, ColArm
from sidechannel.robots import tx90l

# The path cache in a test folder (conftest), not in the user's cache folder.
pytestmark = pytest.mark.usefixtures("private_col_arm_cache")


@pytest.fixture(scope="module")
def geom(private_col_arm_cache):
    return col_arm.path_geometry()


@pytest.fixture(scope="module")
def batch(geom):
    return ColArm().generate(500, np.random.default_rng(5))


def _voxel_centres():
    axes = [ORIGIN[a] + (np.arange(GRID[a]) + 0.5) * VOXEL for a in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)  # C order


def _point_segment_distance(p, a, b):
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(ab @ ab, 1e-300), 0, 1)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


# --- registry -----------------------------------------------------------------------------


def test_registered_with_spec_table():
    assert "col-arm-v1" in list_problems()
    p = get_problem("col-arm")
    assert isinstance(p, ColArm)
    assert (p.name, p.grid_shape, p.side_dim, p.task, p.target_range) == ("Col Arm", (52, 52, 34), 1, "regression", (0.0, 4725.0))
    assert p.spec == "C3/50-M2-C(2,2,3)/50-M2-C(3,3,2)/50-C3/50-F1000-F500"
    assert p.paper_errors == {"activation": 84.0, "mixin": 139.0, "stack": 280.0, "kernel": None, "baseline": 104.0}
    lo, hi = p.side_range()
    assert lo.tolist() == [0.0] and hi.tolist() == [4725.0]
    for word in ("Main channel", "Side channel", "Robot", "Path", "Obstacles", "Collision", "Target", "4725"):
        assert word in ColArm.__doc__


# --- the fixed path ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def path_capsules():
    q = col_arm.arm_path()
    return q, *tx90l.capsules(q)


def test_path_is_a_smooth_closed_loop_within_limits(path_capsules):
    q = path_capsules[0]
    assert q.shape == (STEPS, 6)
    lo, hi = tx90l.JOINT_LIMITS.T
    assert (q >= lo).all() and (q <= hi).all()
    step = np.abs(np.diff(np.concatenate([q, q[:1]]), axis=0))  # includes the wrap 4725 -> 0
    assert step.max() < math.radians(4)
    assert (step.max(axis=1) > 0).all()  # consecutive configurations all differ


def test_path_spans_the_workspace(path_capsules):
    q, _, p1 = path_capsules
    flange = tx90l.flange(q)
    rho = np.hypot(flange[:, 0], flange[:, 1])
    assert rho.min() < 0.2 and rho.max() > 1.05
    assert flange[:, 2].min() < 0.2 and flange[:, 2].max() > 1.5
    assert np.degrees(q[:, 0].min()) < -150 and np.degrees(q[:, 0].max()) > 150
    # every capsule stays inside the grid box
    assert (np.abs(p1[..., :2]) + tx90l.CAPSULE_RADII[:, None] < -ORIGIN[0]).all()


def test_path_is_above_the_floor_and_free_of_self_collision(path_capsules):
    _, p0, p1 = path_capsules
    r = tx90l.CAPSULE_RADII
    lowest = (np.minimum(p0[..., 2], p1[..., 2]) - r)[:, 1:]  # the moving links
    assert lowest.min() > 0.05
    for i, j in tx90l.SELF_COLLISION_PAIRS:
        d = np.array([g3.segment_segment_distance(p0[s, i], p1[s, i], p0[s, j], p1[s, j]) for s in range(0, STEPS, 3)])
        assert d.min() > r[i] + r[j], (i, j)


def test_consecutive_grids_differ_but_little(geom):
    changed = [np.setxor1d(geom.robot_voxels(s), geom.robot_voxels((s + 1) % STEPS)).size for s in range(STEPS)]
    sizes = np.diff(geom.vox_offsets)
    assert min(changed) >= 1
    assert np.median(changed) < 0.1 * sizes.mean()


# --- the cache -------------------------------------------------------------------------------


def _count_builds(monkeypatch) -> list[int]:
    """The steps of every path geometry built from scratch from now on in this test."""
    builds, build = [], col_arm.build_path_geometry

    def counted(steps: int = STEPS):
        builds.append(steps)
        return build(steps)

    monkeypatch.setattr(col_arm, "build_path_geometry", counted)
    return builds


def _assert_same_geometry(a, b) -> None:
    for name in col_arm._FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_cache_file_is_built_once_and_reused(tmp_path, monkeypatch):
    monkeypatch.setenv("SIDECHANNEL_CACHE_DIR", str(tmp_path))  # an empty cache folder, as a first-time user's
    builds = _count_builds(monkeypatch)
    path = col_arm.cache_file()
    first = col_arm.path_geometry()
    assert builds == [STEPS] and path.parent == tmp_path
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary file left
    col_arm._MEMO.pop(path)  # nothing in memory, as in a new process
    again = col_arm.path_geometry()
    assert builds == [STEPS]  # read from the file, not built again
    _assert_same_geometry(again, first)
    col_arm._MEMO.pop(path)
    assert col_arm.cache_file(100) != path  # the key covers the path parameters


def test_corrupt_cache_is_rebuilt(tmp_path, monkeypatch, geom):
    good = col_arm.cache_file().read_bytes()  # the test session's cache, built for `geom`
    monkeypatch.setenv("SIDECHANNEL_CACHE_DIR", str(tmp_path))
    path = col_arm.cache_file()
    path.write_bytes(good[: len(good) // 3])
    builds = _count_builds(monkeypatch)
    rebuilt = col_arm.path_geometry()
    assert builds == [STEPS]  # the unreadable file was not taken as a cache
    _assert_same_geometry(rebuilt, geom)
    col_arm._MEMO.pop(path)
    with np.load(path) as f:  # the file now holds the fresh build
        for name in col_arm._FIELDS:
            np.testing.assert_array_equal(f[name], getattr(rebuilt, name), err_msg=name)
    _assert_same_geometry(col_arm.path_geometry(), geom)
    assert builds == [STEPS]  # the file is whole again: read, not rebuilt
    col_arm._MEMO.pop(path)


def test_a_cache_write_cut_short_leaves_no_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("SIDECHANNEL_CACHE_DIR", str(tmp_path))

    def cut_short(f, **arrays):  # half a zip file, then Ctrl-C
        f.write(b"PK\x03\x04" + bytes(1000))
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(col_arm.np, "savez", cut_short)
        with pytest.raises(KeyboardInterrupt):
            col_arm.path_geometry(64)
    assert list(tmp_path.iterdir()) == []  # neither a partial cache nor its temporary file
    whole = col_arm.path_geometry(64)
    col_arm._MEMO.pop(col_arm.cache_file(64))
    with np.load(col_arm.cache_file(64)) as f:
        np.testing.assert_array_equal(f["vox_index"], whole.vox_index)
    assert [p.name for p in tmp_path.iterdir()] == [col_arm.cache_file(64).name]


def test_cache_matches_a_fresh_build_of_a_short_path():
    small = col_arm.build_path_geometry(64)
    q = col_arm.arm_path(64)
    np.testing.assert_allclose(small.q, q)
    p0, p1 = tx90l.capsules(q)
    lo = np.minimum(p0, p1) - tx90l.CAPSULE_RADII[:, None]
    for s in range(64):  # each block's boxes hold every capsule of its steps
        assert (small.box_lo[s // col_arm.BLOCK] <= lo[s] + 1e-12).all()


# --- voxels ------------------------------------------------------------------------------------


def test_robot_voxels_match_point_in_capsule(geom):
    centres = _voxel_centres()
    for s in (0, 1, 1234, 3000, STEPS - 1):
        inside = np.zeros(len(centres), dtype=bool)
        for link in range(7):
            inside |= _point_segment_distance(centres, geom.p0[s, link], geom.p1[s, link]) <= geom.radii[link]
        np.testing.assert_array_equal(geom.robot_voxels(s), np.flatnonzero(inside))


def test_grid_is_robot_plus_cylinders(batch, geom):
    centres = _voxel_centres()
    for e in range(0, 500, 50):
        expected = np.zeros(len(centres), dtype=bool)
        expected[geom.robot_voxels(int(batch.side[e, 0]))] = True
        for cx, cy, radius, height in batch.cylinders[e]:
            if not np.isnan(cx):
                expected |= (np.hypot(centres[:, 0] - cx, centres[:, 1] - cy) <= radius) & (centres[:, 2] <= height)
        np.testing.assert_array_equal(batch.main[e].reshape(-1).astype(bool), expected)


# --- targets -------------------------------------------------------------------------------------


def _walk_the_path(k, cylinders, p0, p1):
    """Steps from k (cyclically) to the first step where some capsule meets some cylinder."""
    r = tx90l.CAPSULE_RADII
    for j in range(STEPS):
        s = (k + j) % STEPS
        for cx, cy, radius, height in cylinders:
            for link in range(7):
                a, b = p0[s, link], p1[s, link]
                if g3.segment_cylinder_distance(*a, *b, cx, cy, radius, height) <= r[link]:
                    return j
    return None


@pytest.mark.parametrize("require_collision", [True, False])
def test_targets_match_walking_the_path(require_collision, path_capsules):
    _, p0, p1 = path_capsules  # from the kinematics, not from the cache
    p = ColArm(require_collision=require_collision)
    b = p.generate(25, np.random.default_rng(100 + require_collision))
    never = 0
    for e in range(len(b)):
        cyl = b.cylinders[e][~np.isnan(b.cylinders[e, :, 0])]
        j = _walk_the_path(int(b.side[e, 0]), cyl, p0, p1)
        assert b.target[e] == (p.no_collision if j is None else j)
        never += j is None
    if require_collision:
        assert never == 0


def test_no_collision_value_is_the_cap():
    p = ColArm(require_collision=False)
    far = np.array([[[1.3, 1.3, 0.2, 1.8]]])  # a person in a corner, out of reach
    assert p.steps_to_collision(np.array([0]), far, np.array([1]))[0] == -1
    b = p.generate(300, np.random.default_rng(9))
    assert (b.target == 4725).any()


def test_target_distribution_and_ranges(batch):
    t = batch.target
    assert batch.main.dtype == np.uint8 and batch.main.shape == (500, *GRID)
    assert batch.side.dtype == np.float32 and batch.side.shape == (500, 1)
    assert t.dtype == np.float32 and t.min() >= 0 and t.max() <= 4725
    assert (t == np.round(t)).all()
    q = np.quantile(t, [0.25, 0.5, 0.75])
    print(f"\nCol Arm targets: {np.mean(t == 0):.1%} zero, quartiles {q}, mean {t.mean():.0f}, std {t.std():.0f}")
    assert 0.05 < np.mean(t == 0) < 0.35  # some examples already collide, most do not
    assert q[2] > 300


def test_people_stay_clear_of_the_base(batch):
    cyl = batch.cylinders.reshape(-1, 4)
    cyl = cyl[~np.isnan(cyl[:, 0])]
    assert (np.hypot(cyl[:, 0], cyl[:, 1]) - cyl[:, 2] >= 0.25).all()
    assert (np.maximum(np.abs(cyl[:, 0]), np.abs(cyl[:, 1])) + cyl[:, 2] <= 1.56).all()


def test_dataset_file_round_trip(tmp_path, geom):
    from sidechannel.data import open_dataset, write_dataset

    p = ColArm()
    path = write_dataset(tmp_path / "arm.h5", p, 24, seed=1, chunk=16, workers=1, progress=False)
    with open_dataset(path, "col-arm-v1") as ds:
        got = ds.load()
    seeds = np.random.SeedSequence(1).spawn(2)
    direct = [p.generate(n, np.random.default_rng(s)) for s, n in zip(seeds, (16, 8))]
    for name in ("main", "side", "target"):
        np.testing.assert_array_equal(getattr(got, name), np.concatenate([getattr(d, name) for d in direct]))


def test_two_worker_file_after_use_in_this_process(tmp_path, geom):
    assert_two_worker_file_equals_one_worker(ColArm(), tmp_path)


def test_pictures(tmp_path, geom):
    from typer.testing import CliRunner

    from sidechannel.cli import app

    out = tmp_path / "arm.png"
    result = CliRunner().invoke(app, ["show", "col-arm", "--n", "2", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert out.stat().st_size > 10_000


@pytest.mark.parametrize(
    "params",
    [
        {"num_cylinders": (0, 0)},
        {"num_cylinders": (3, 2)},
        {"radius": (0.2, 1.0), "clearance": 0.5},
        {"height": (0.0, 1.0)},
        {"clearance": -0.1},
    ],
)
def test_bad_parameters_are_user_errors(params):
    from sidechannel.errors import UserError

    with pytest.raises(UserError):
        get_problem("col-arm", **params)


def test_impossible_collision_requirement_is_a_user_error(geom):
    from sidechannel.errors import UserError

    with pytest.raises(UserError, match="too rare"):
        ColArm(clearance=1.2).generate(5, np.random.default_rng(0))  # people out of reach


def test_unwritable_cache_folder_still_works(tmp_path, geom, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("SIDECHANNEL_CACHE_DIR", str(blocker / "cache"))
    with pytest.warns(UserWarning, match="cannot cache"):
        again = col_arm.path_geometry()
    np.testing.assert_array_equal(again.vox_index, geom.vox_index)
