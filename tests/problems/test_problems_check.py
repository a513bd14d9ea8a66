"""The public problem checker: every registered problem passes it, and each rule catches
a problem that breaks it (so a pass means something)."""

from __future__ import annotations

import dataclasses
import pickle
from dataclasses import dataclass

import numpy as np
import pytest
import toy_problem  # noqa: F401  (registers the toy problems: a user's own problem is checked too)
from toy_problem import ToyLookup

from sidechannel.data import open_dataset, write_dataset
from sidechannel.problems import Batch, ProblemCheckError, check_problem, get_problem, list_problems, register_variant


@pytest.mark.parametrize("pid", list_problems())
def test_every_registered_problem_passes(pid, private_col_arm_cache):
    check_problem(get_problem(pid))


# --- each rule catches its fault ------------------------------------------------------------


@dataclass(frozen=True)
class Good(ToyLookup):
    """A valid problem to break one rule at a time.

    | Item         | Value                      |
    |--------------|----------------------------|
    | Main channel | as Toy lookup              |
    | Side channel | as Toy lookup              |
    | Target       | as Toy lookup; `scale` (1) |

    Version history: v1, first version.
    """

    id = "good-v1"
    scale: int = 1


def broken(doc: str | None = None, **methods) -> Good:
    """An instance of a subclass of Good with some methods or class attributes replaced."""
    cls = type("Broken", (Good,), {"__doc__": Good.__doc__ if doc is None else doc, "id": "broken-v1", **methods})
    return dataclass(frozen=True)(cls)()


def as_batch(**change):
    """A `generate` that returns Good's batch with some fields changed."""

    def generate(self, n, rng):
        b = Good.generate(self, n, rng)
        return Batch(**{"main": b.main, "side": b.side, "target": b.target, **{k: f(b) for k, f in change.items()}})

    return generate


def test_good_passes():
    check_problem(Good())


@pytest.mark.parametrize(
    "problem, rule, words",
    [
        (broken(id="Bad Id"), "attributes", "with a version"),
        (broken(task="ranking"), "attributes", "task must be"),
        (broken(target_range=(0.0, 2.0)), "attributes", "(0, num_classes - 1)"),
        (broken(doc="No table here. `scale`. Version history: v1."), "spec-table", "'| Item | Value |'"),
        (broken(doc=Good.__doc__.replace("`scale` (1)", "scale 1")), "spec-table", "never names parameter `scale`"),
        (broken(doc=Good.__doc__.replace("Version history", "History")), "spec-table", "Version history"),
        (broken(params=lambda self: {"scale": 1, "extra": 2}), "params-round-trip", "every dataclass field"),
        (broken(params=lambda self: {"scale": np.int64(1)}), "params-round-trip", "plain JSON data"),
        (broken(side_range=lambda self: (np.zeros(3), np.ones(3))), "side-range", "shape (2,)"),
        (broken(generate=as_batch(side=lambda b: b.side.astype(np.float64))), "batch", "side must be (64, 2) float32"),
        (broken(generate=as_batch(main=lambda b: b.main[:, :5])), "batch", "main must be (64, 6, 6) uint8"),
        (broken(generate=as_batch(main=lambda b: 2 * b.main)), "grid-values", "only 0 and 1"),
        (broken(generate=as_batch(side=lambda b: b.side * 10)), "side-in-range", "outside"),
        (broken(generate=as_batch(side=lambda b: np.where(b.side > 1, np.nan, b.side).astype(np.float32))), "side-in-range", "non-finite"),
        (broken(generate=as_batch(target=lambda b: b.target + 1)), "target-in-range", "outside target_range"),
        (
            broken(generate=lambda self, n, rng: Good.generate(self, n, np.random.default_rng(np.random.randint(9)))),
            "determinism",
            "seed 0 differ",
        ),
        (broken(generate=lambda self, n, rng: Good.generate(self, n, np.random.default_rng(0))), "seeds-differ", "same grids"),
    ],
)
def test_each_rule_catches_its_fault(problem, rule, words):
    with pytest.raises(ProblemCheckError, match="broken-v1|Bad Id") as err:
        check_problem(problem)
    assert err.value.rule == rule and words in str(err.value), str(err.value)


def flip(self, batch, element):
    # A mirror of the 6 x 6 grid that forgets to move the side channel with it is fine
    # for this rule set (Good's label ignores positions); the faults below are the point.
    main = np.where((element == 1)[:, None, None], batch.main[:, ::-1], batch.main)
    return Batch(main=np.ascontiguousarray(main), side=batch.side.copy(), target=batch.target.copy())


def test_symmetry_rules():
    check_problem(broken(symmetries=("identity", "flip"), _transform=flip))
    cases = [
        (("flip", "identity"), flip, "first element must be 'identity'"),
        (("identity", "identity"), flip, "unique names"),
        (("identity", "flip"), lambda self, b, e: flip(self, b, 1 - e), "identity changes main"),
        (
            ("identity", "flip"),
            lambda self, b, e: Batch(b.main, np.where((e == 1)[:, None], 9 * b.side, b.side), b.target),
            "transform by flip: side",
        ),
    ]

    def in_place(self, b, e):
        b.main[e == 1] = 0  # writes into the caller's batch
        return flip(self, b, e)

    cases.append((("identity", "flip"), in_place, "changed its input batch's main in place"))
    for names, transform, words in cases:
        with pytest.raises(ProblemCheckError, match="rule '(symmetries|side-in-range)'") as err:
            check_problem(broken(symmetries=names, _transform=transform))
        assert words in str(err.value), str(err.value)


def test_rule_names_the_problem_and_the_rule():
    with pytest.raises(ProblemCheckError) as err:
        check_problem(broken(generate=as_batch(target=lambda b: b.target + 5)))
    assert str(err.value).startswith("problem broken-v1 breaks rule 'target-in-range': generate: target")
    assert dataclasses.is_dataclass(Good) and err.value.rule == "target-in-range"


# --- named variants ---------------------------------------------------------------------------

VARIANTS = [pid for pid in list_problems() if get_problem(pid).variant_of]


def test_the_calibrated_variants_exist():
    assert {get_problem(pid).variant_of for pid in VARIANTS} >= {"2d-block-v1", "2d-indep-v1", "3d-block-v1", "simulation-v1"}


@pytest.mark.parametrize("pid", VARIANTS)
def test_variant_is_its_parent_with_other_defaults(pid):
    variant = get_problem(pid)
    parent = get_problem(variant.variant_of)
    cls = type(variant)
    assert cls.__bases__ == (type(parent),) and cls.variant_of == parent.id
    # No code of its own: every method is the parent's.
    own = {k for k, v in vars(cls).items() if callable(v) and not k.startswith("__")}
    assert own == set(), own
    assert variant.symmetries == parent.symmetries and variant.paper_errors == parent.paper_errors
    assert variant.params() != parent.params() and type(parent)(**variant.params()).params() == variant.params()
    assert f"`{pid}`" in type(parent).__doc__  # documented in the parent's spec table
    assert pickle.loads(pickle.dumps(variant)) == variant  # worker processes receive it


def test_variant_file_round_trip(tmp_path):
    problem = get_problem("2d-block-paperbase", endpoints_free=False)
    path = write_dataset(tmp_path / "v.h5", problem, 50, seed=0, workers=1, progress=False)
    with open_dataset(path, "2d-block-paperbase") as ds:
        assert ds.problem == problem and ds.problem.id == "2d-block-paperbase-v1"
        np.testing.assert_array_equal(
            ds.load().target, problem.generate(50, np.random.default_rng(np.random.SeedSequence(0).spawn(1)[0])).target
        )


def test_variant_of_unknown_parameter_is_refused():
    with pytest.raises(ValueError, match="no parameter colour"):
        register_variant(Good, "GoodRed", "good-red-v1", name="Good (red)", note="", colour="red")
