"""A faster, bit-identical frame query for ``lerobot-train`` on image datasets (a runtime patch).

Why: LeRobot 0.6.1's ``DatasetReader._query_hf_dataset`` fetches each delta-timestamp window
(SmolVLA: the 10-action chunk, plus the image and state at offset 0) with
``hf_dataset[key][indices]``. Under the ``set_transform`` format LeRobot installs, ``datasets``
4.x answers that by formatting *every* column of those rows, so each training sample decodes
its PNG image 13 times (1 + 1 + 10 + 1) and deep-copies the dataset's features per query. On
the demo's 64x64 images that is ~75 % of a training step (``docs/paper-demo.md``, "Training
cost").

What: :func:`install` makes ``get_item`` and that query read every column from a per-reader
tensor cache, built once per loaded dataset through LeRobot's own transform (the demo's 6 253
64x64 frames: ~300 MB of float32 images). Every value is the one the stock code returns (same
transform, same dtype, a fresh tensor per item; :func:`check_identical` compares whole items,
and the demo's test trains a few steps both ways and compares the weights bit for bit), so
training is unchanged; only the time goes.

Resuming: LeRobot 0.6.1 restores the global RNG state from the checkpoint *before* it creates
the data iterator, and creating a ``DataLoader`` iterator draws a base seed from the global
torch RNG; an uninterrupted run drew that value at step 1, so after a resume every later
flow-matching noise and time draw is shifted by one value and the weights differ from the
uninterrupted run's after the first resumed step (measured: step 3's loss 1.763 instead of
2.254 on a run resumed at step 2). :func:`main` (used by :mod:`.train`) therefore fetches the
*first* batch of a resumed run with the RNG state put back afterwards (:func:`cycle_keeping_rng`;
with ``num_workers=0`` that base seed is used for nothing else). The demo's test checks that a
run killed after its first checkpoint and resumed ends with the uninterrupted run's weights, byte
for byte.
"""

from __future__ import annotations

import torch

_IMAGE_DTYPES = ("image",)


def _relative(reader, q_idx):
    m = reader._absolute_to_relative_idx
    return q_idx if m is None else [m[i] for i in q_idx]


def _columns(reader) -> dict | None:
    """Every column of the reader's dataset as one tensor (row i = the stock row's value), built
    once per loaded dataset through LeRobot's own transform; None if a column is not a tensor."""
    hf = reader.hf_dataset
    cache = reader.__dict__.get("_steermap_columns")
    if cache is None or cache[0] is not hf:
        cols: dict | None = {}
        for name in hf.column_names:
            values = hf.select_columns([name])[:][name]
            if not values or not all(isinstance(v, torch.Tensor) for v in values):
                cols = None  # e.g. a language column: the stock path serves this dataset
                break
            cols[name] = torch.stack(values)
        cache = reader._steermap_columns = (hf, cols)
    return cache[1]


def fast_query(reader, query_indices: dict[str, list[int]]) -> dict:
    """The stock ``_query_hf_dataset``'s result, read from :func:`_columns`."""
    cols = _columns(reader)
    if cols is None:
        return _installed["query"](reader, query_indices)
    return {
        key: cols[key][_relative(reader, q_idx)]  # a new tensor, as torch.stack's
        for key, q_idx in query_indices.items()
        if key not in reader._meta.video_keys
    }


class _Rows:
    """Stands in for the reader's ``hf_dataset`` during one ``get_item``: ``[int]`` is served from
    :func:`_columns` (copies, never views of the cache); everything else goes to the dataset."""

    def __init__(self, source, cols):
        self.source, self.cols = source, cols

    def __getitem__(self, key):
        if isinstance(key, int):
            return {name: col[key].clone() for name, col in self.cols.items()}
        return self.source[key]

    def __getattr__(self, name):
        return getattr(self.source, name)


def fast_get_item(reader, idx) -> dict:
    """The stock ``get_item`` with the frame's own row read from :func:`_columns`."""
    cols = _columns(reader)
    if cols is None:
        return _installed["get_item"](reader, idx)
    hf = reader.hf_dataset
    reader.hf_dataset = _Rows(hf, cols)
    reader._steermap_columns = (reader.hf_dataset, cols)  # the query sees the same cache
    try:
        return _installed["get_item"](reader, idx)
    finally:
        reader.hf_dataset = hf
        reader._steermap_columns = (hf, cols)


_installed = {}


def install() -> None:
    """Patch ``DatasetReader.get_item`` and ``_query_hf_dataset`` (idempotent; :func:`uninstall`
    restores them)."""
    from lerobot.datasets.dataset_reader import DatasetReader

    if "query" not in _installed:
        _installed["query"] = DatasetReader._query_hf_dataset
        _installed["get_item"] = DatasetReader.get_item
        DatasetReader._query_hf_dataset = fast_query
        DatasetReader.get_item = fast_get_item


def uninstall() -> None:
    from lerobot.datasets.dataset_reader import DatasetReader

    if "query" in _installed:
        DatasetReader._query_hf_dataset = _installed.pop("query")
        DatasetReader.get_item = _installed.pop("get_item")


def check_identical(dataset, indices) -> int:
    """Compare the stock and the fast path on ``dataset``'s items at ``indices`` (a
    ``LeRobotDataset`` with delta timestamps): every value of every item, dtype and shape
    included. Returns how many values were compared; raises ``AssertionError`` on a difference."""
    was = "query" in _installed
    uninstall()
    stock = [dataset[int(i)] for i in indices]
    install()
    try:
        fast = [dataset[int(i)] for i in indices]
    finally:
        if not was:
            uninstall()
    n = 0
    for i, a, b in zip(indices, stock, fast, strict=True):
        assert list(a) == list(b), (i, list(a), list(b))
        for k in a:
            if isinstance(a[k], torch.Tensor):
                assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape and torch.equal(a[k], b[k]), (i, k)
            else:
                assert a[k] == b[k], (i, k)
            n += 1
    return n


def cycle_keeping_rng(iterable):
    """LeRobot's ``cycle`` (restart the iterable when exhausted), except that fetching the first
    batch leaves the global torch RNG as it was (see the module docstring: resume)."""
    state = torch.random.get_rng_state()
    iterator = iter(iterable)  # accelerate's loader is a generator: its body runs on the first next()
    try:
        first = next(iterator)
    except StopIteration:
        return
    torch.random.set_rng_state(state)
    yield first
    while True:
        try:
            yield next(iterator)
        except StopIteration:
            iterator = iter(iterable)


def main(argv=None) -> int:
    """``python -m paper_demo.fast_loading ARGS``: ``lerobot.scripts.lerobot_train`` with
    :func:`install`, and :func:`cycle_keeping_rng` when ARGS resume a run (``--resume=true``)."""
    import sys

    args = list(sys.argv[1:] if argv is None else argv)
    install()
    from lerobot.scripts import lerobot_train

    if "--resume=true" in args:
        lerobot_train.cycle = cycle_keeping_rng
    sys.argv = [lerobot_train.__file__, *args]
    lerobot_train.main()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
