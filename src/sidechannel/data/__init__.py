"""Dataset files (`sidechannel.data`): the labelled examples of one problem in one HDF5 file (paper Section IV:
"millions of examples are available for training").

Layout (format version 1); a file in this layout, however it was made, can be trained on:

    main     uint8, (n, ceil(cells / 8)) with attribute packbits = 1: each grid flattened
             in C order and bit-packed by np.packbits (what `write_dataset` writes), or
             (n, *grid_shape) 0/1 values without that attribute
    side     float32, (n, side_dim)
    target   int64 class labels (classification) or float32 values (regression), (n,)
    attrs    format_version = 1, problem_id (e.g. "2d-block-v1"), complete = True, and
             optionally params (JSON of the generator parameters; defaults otherwise),
             seed, n, chunk, package_version, format = "sidechannel-dataset";
             problem (JSON) makes the file self-describing: written by `import_arrays`
             (`sidechannel import`), it describes the user's own problem (grid shape,
             side size, task, classes or target range, side range, network; see
             problems/imported.py) and problem_id is then its name, registered nowhere

`write_dataset` generates in chunks of `chunk` rows; chunk i is drawn from child i of
`np.random.SeedSequence(seed)`, so a file is a function of (problem, params, seed,
chunk) whatever the number of workers. It writes to a temporary file in the same
folder, sets `complete` last, and renames it into place, so an interrupted run never
leaves a file that looks finished. Datasets are gzip-compressed (level 1) with
fletcher32 checksums, so corruption is detected on reading instead of being trained on.
Bit-packing then gzip gives 20 bytes per 2D Block example (400 raw) and writes about
four times faster than gzip alone.

`open_dataset` reads lazily: rows are decoded only when asked for, so a file larger
than memory can be trained on. `iter_batches` shuffles in two levels because random
single rows are slow to read from compressed chunks: it visits the storage blocks
(HDF5 chunks of contiguous rows) in random order, fills a buffer of about
`buffer_bytes` of decoded rows from several blocks, and shuffles rows within it.

What lives here, and what it may import (the core's leaves, `problems`, never the trainer
or the experiments): `format` (the layout and its sizes), `generate` (writing),
`read` (reading, and the problem a file names), `validate` (checks on files from
anywhere), `arrays` (importing the user's own arrays).
"""

from sidechannel.data.arrays import import_arrays, load_arrays
from sidechannel.data.format import FORMAT_VERSION, available_memory, check_memory, example_bytes
from sidechannel.data.generate import save_batch, write_dataset
from sidechannel.data.read import (
    DatasetFile,
    concat_batches,
    config_problem,
    dataset_rows,
    fingerprint,
    open_dataset,
    resolve_problem,
    take_rows,
)

__all__ = [
    "FORMAT_VERSION",
    "DatasetFile",
    "available_memory",
    "check_memory",
    "concat_batches",
    "config_problem",
    "dataset_rows",
    "example_bytes",
    "fingerprint",
    "import_arrays",
    "load_arrays",
    "open_dataset",
    "resolve_problem",
    "save_batch",
    "take_rows",
    "write_dataset",
]
