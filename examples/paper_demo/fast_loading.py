"""A faster, bit-identical frame query for ``lerobot-train`` on image datasets (a runtime patch).

Why: LeRobot 0.6.1's ``DatasetReader._query_hf_dataset`` fetches each delta-timestamp window
(SmolVLA: the 10-action chunk, plus the image and state at offset 0) with
``hf_dataset[key][indices]``. Under the ``set_transform`` format LeRobot installs, ``datasets``
4.x answers that by formatting *every* column of those rows, so each training sample decodes
its PNG image 13 times (1 + 1 + 10 + 1) and deep-copies the dataset's features per query. On
the demo's 64x64 images that is ~75 % of a training step (``docs/paper-demo.md``, "Training
cost").

What: :func:`install` replaces that one method with a version that reads non-image columns
from a per-reader tensor cache (built once per column, through the same transform) and formats
only the queried column for image keys. Every value is the one the stock method returns
(same transform, same dtype; :func:`check_identical` compares them, and the demo's test trains
a few steps both ways and compares the weights bit for bit), so training is unchanged; only the
time goes.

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


def fast_query(reader, query_indices: dict[str, list[int]]) -> dict:
    """The stock ``_query_hf_dataset``'s result, without formatting the rows' other columns."""
    hf = reader.hf_dataset
    cache = reader.__dict__.get("_steermap_cache")
    if cache is None or cache[0] is not hf:  # (re)built whenever the reader loads its dataset
        cache = reader._steermap_cache = (hf, {})
    cols = cache[1]
    result: dict = {}
    for key, q_idx in query_indices.items():
        if key in reader._meta.video_keys:
            continue
        rel = _relative(reader, q_idx)
        if reader._meta.features[key]["dtype"] in _IMAGE_DTYPES:
            sub = cols.get(("column", key))
            if sub is None:
                sub = cols[("column", key)] = hf.select_columns([key])
            result[key] = torch.stack(sub[rel][key])
        else:
            col = cols.get(key)
            if col is None:
                col = cols[key] = torch.stack(hf.select_columns([key])[:][key])
            result[key] = col[rel]
    return result


_installed = {}


def install() -> None:
    """Patch ``DatasetReader._query_hf_dataset`` (idempotent; :func:`uninstall` restores it)."""
    from lerobot.datasets.dataset_reader import DatasetReader

    if "stock" not in _installed:
        _installed["stock"] = DatasetReader._query_hf_dataset
        DatasetReader._query_hf_dataset = fast_query


def uninstall() -> None:
    from lerobot.datasets.dataset_reader import DatasetReader

    if "stock" in _installed:
        DatasetReader._query_hf_dataset = _installed.pop("stock")


def check_identical(dataset, indices) -> int:
    """Compare the stock and the fast query on ``dataset``'s items at ``indices`` (a
    ``LeRobotDataset`` with delta timestamps); returns how many tensors were compared, raises
    ``AssertionError`` on the first difference."""
    from lerobot.datasets.dataset_reader import DatasetReader

    stock = _installed.get("stock", DatasetReader._query_hf_dataset)
    reader = dataset._ensure_reader()
    if reader.hf_dataset is None:
        reader.load_and_activate()
    n = 0
    for idx in indices:
        item = reader.hf_dataset[int(idx)]
        q, _ = reader._get_query_indices(item["index"].item(), item["episode_index"].item())
        a, b = stock(reader, q), fast_query(reader, q)
        assert a.keys() == b.keys(), (a.keys(), b.keys())
        for k in a:
            assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape and torch.equal(a[k], b[k]), (idx, k)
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
