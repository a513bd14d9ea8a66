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
