"""The bounds on what a user or a file may ask for, in one place (beyond the paper).

Every number here is far above what the paper's problems and networks use (its largest
grid is 3D Block's 52x52x34 = 91,936 cells, its largest network about 107 million
parameters) and far below what would exhaust a machine. Going past one is a one-line
`UserError` naming the limit, given before any file or folder is written: the bounds
exist so that a typo (`--classes 1000000000000`) or a hostile file (a dataset's
`problem` attribute claiming a grid of 10^12 cells) is refused instead of starting an
allocation of hundreds of terabytes.

| limit              | value                 | what it bounds                                                        |
|--------------------|-----------------------|-----------------------------------------------------------------------|
| MAX_NAME           | 64 characters         | an imported problem's name (`import --name`)                          |
| MAX_CLASSES        | 65,536                | classes of a classification problem (`--classes`, the largest label) |
| MAX_GRID_SIDE      | 65,536 cells          | each side of a grid                                                   |
| MAX_GRID_CELLS     | 2^24 = 16,777,216     | cells of one grid (4096 x 4096, 256 x 256 x 256)                      |
| MAX_SIDE_DIM       | 65,536                | entries of a side-channel vector                                      |
| MAX_SPEC_CHARS     | 1,000 characters      | a layer spec string                                                   |
| MAX_LAYER_SIZE     | 1,000,000             | each number of a spec token (kernel side, kernels, pool rate, width)  |
| MAX_MODEL_BYTES    | 2^32 bytes = 4 GiB    | the tensors an architecture creates while it is built (its weights)   |
| MAX_ATTRIBUTE_BYTES| 2^23 bytes = 8 MiB    | a JSON attribute of a dataset file (`problem`, `params`)              |
| MAX_JSON_DEPTH     | 16                    | nesting of such an attribute (an imported description needs 3)        |
| MAX_JSON_DIGITS    | 40 digits             | an integer in such an attribute                                       |

The bounds on the command line's numbers and TrainConfig's fields (each option's row is in
`sidechannel.options`; the paper's runs use at most 1,000,000 examples, 200 a batch and a
few hundred thousand steps):

| limit              | value                 | what it bounds                                                        |
|--------------------|-----------------------|-----------------------------------------------------------------------|
| SEED_MAX           | 2^63 - 1              | a seed (torch.manual_seed and numpy's SeedSequence both take it)      |
| MAX_EXAMPLES       | 10^12                 | examples of a set or a file (`--train-size`, `generate --n`, ...)     |
| MAX_BATCH          | 1,000,000             | examples of one mini-batch or forward pass (`--batch-size`)           |
| MAX_STEPS          | 10^9                  | optimizer steps of a run, and every count of steps (`--eval-every`)   |
| MAX_TOTAL_STEPS    | 10^12                 | the steps a whole study may spend (`tune --total-steps`)              |
| MAX_EPOCHS         | 1,000,000             | passes over a training set (`--epochs`)                               |
| MAX_SECONDS        | 10^9 s (31 years)     | a time budget (`--time-limit`, `recipes --seconds`, `tune --timeout`) |
| MAX_LR             | 10                    | a learning rate (Adam diverges far below it)                          |
| MAX_WEIGHT_DECAY   | 1,000                 | AdamW's decoupled weight decay                                        |
| MAX_TRIALS         | 1,000,000             | trials of a study (`tune --trials`)                                   |
| MAX_JOBS           | 256                   | runs or trials at once (`--jobs`)                                     |
| MAX_THREADS        | 256                   | torch threads per run (`--threads`)                                   |
| MAX_WORKERS        | 256                   | generator processes (`generate --workers`)                            |
| MAX_CHUNK          | 2^20 = 1,048,576      | examples per generator chunk (`generate --chunk`)                     |
| MAX_PICTURES       | 64                    | examples drawn in one figure (`show --n`, `plot maps --n`)            |
| MAX_SCENES         | 1,000,000             | planning queries (`plan --scenes`)                                    |
| MAX_NODES          | 100,000               | roadmap nodes of a planner's first round (`plan --nodes`)             |
| MAX_NEIGHBORS      | 1,000                 | candidate edges per roadmap node (`plan --neighbors`)                 |
| MAX_ROUNDS         | 10                    | planner rounds, each doubling the nodes (`plan --rounds`)             |
| MAX_TEXT           | 65,536 characters     | any other text option: a name, a path, a list (1,000 seeds: 20,000)   |

A float of an imported problem (side values, targets and their declared ranges) must
be finite as a float32 with a magnitude of at most `MAX_VALUE` (half of float32's
largest, so that a range's HIGH - LOW is finite too).
"""

from __future__ import annotations

MAX_NAME = 64
MAX_CLASSES = 65_536
MAX_GRID_SIDE = 65_536
MAX_GRID_CELLS = 2**24
MAX_SIDE_DIM = 65_536
MAX_SPEC_CHARS = 1_000
MAX_LAYER_SIZE = 1_000_000
MAX_MODEL_BYTES = 2**32
MAX_ATTRIBUTE_BYTES = 2**23
MAX_JSON_DEPTH = 16
MAX_JSON_DIGITS = 40
MAX_VALUE = 1.7e38  # float32's largest is 3.4028235e38

SEED_MAX = 2**63 - 1
MAX_EXAMPLES = 10**12
MAX_BATCH = 1_000_000
MAX_STEPS = 10**9
MAX_TOTAL_STEPS = 10**12
MAX_EPOCHS = 1_000_000
MAX_SECONDS = 10**9
MAX_LR = 10.0
MAX_WEIGHT_DECAY = 1e3
MAX_TRIALS = 1_000_000
MAX_JOBS = 256
MAX_THREADS = 256  # a Ray task's node may have more cores than this machine
MAX_WORKERS = 256
MAX_CHUNK = 2**20  # 2 x workers chunks are in memory at once
MAX_PICTURES = 64
MAX_SCENES = 1_000_000
MAX_NODES = 100_000
MAX_NEIGHBORS = 1_000
MAX_ROUNDS = 10
MAX_TEXT = 65_536


def short(text: str, limit: int = 40) -> str:
    """`repr(text)`, cut to about `limit` characters with the full length said, for
    quoting a user's value in a one-line message without quoting a megabyte."""
    if len(text) <= limit:
        return repr(text)
    return f"{text[:limit]!r}... ({len(text):,} characters)"


def digits(text: str) -> str:
    """A number written in a user's text, for a message: itself up to 20 digits, else
    how many digits it has."""
    return text if len(text) <= 20 else f"of {len(text):,} digits"
