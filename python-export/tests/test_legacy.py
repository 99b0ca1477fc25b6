"""Legacy DiMaS .pt conversion: restricted loading, and the converted artifact applies like the authors' rule."""

from __future__ import annotations

import pickle
import warnings

import numpy as np
import pytest

from helpers.export import rust_cross_check, small_data
from helpers.skip_policy import require
from steermap_export.data.features import speed
from steermap_export.errors import ExportError
from steermap_export.fit.legacy import RestrictedUnpickler, convert_legacy, load_legacy, restricted_loads
from steermap_export.reference import Steerer, validate_deep


def build_legacy_dict(data, numItermax=100, classifiers_as_bytes=False):
    """Build the dict exactly as the authors' fm_steering_generate_OT does (numpy instead of torch)."""
    import ot
    from sklearn.svm import SVC

    phi = speed(data.action)
    lo, hi = float(np.quantile(phi, 0.25)), float(np.quantile(phi, 0.75))
    clfs, cps, xss, xts = [], [], [], []
    for m in range(data.num_steps):
        X = np.asarray(data.hidden[m], np.float32)
        idx = list(np.where(phi < lo)[0]) + list(np.where(phi > hi)[0])
        y = (phi[idx] > hi).astype(int)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            clf = SVC(C=0.1, kernel="linear", probability=True).fit(X[idx], y)
        clfs.append(pickle.dumps(clf) if classifiers_as_bytes else clf)
        Xs, Xt = X[phi > hi], X[phi < lo]
        val = ot.lowrank.lowrank_sinkhorn(X_s=Xs, X_t=Xt, reg=0.0001, numItermax=numItermax, log=True)
        coupling = np.dot(np.dot(val[0], np.diag(1.0 / val[2])), val[1].T)
        coupling = coupling.shape[0] * coupling
        cps.append(coupling.astype(np.float32))
        xss.append(Xs)
        xts.append(Xt)
    return {
        "mode": "classifier",
        "kernel": "linear",
        "layer_num": 14,
        "low_thresh": lo,
        "high_thresh": hi,
        "low_quantile": 0.25,
        "high_quantile": 0.75,
        "classifiers": clfs,
        "ot_couplings": cps,
        "ot_Xs": xss,
        "ot_Xt": xts,
    }


def paper_apply(obj, m, h, direction, alpha, normalise_rows=False):
    """The authors' apply rule (utils_internals.apply_steering_ot_flow_matching_with_classifier_*).

    Returns (output, fired, p_fast, s): ``s`` is the used coupling row's sum (decrease) or 1.
    ``normalise_rows``: divide the coupling row by its sum first (what a spec artifact stores: its
    plan rows are probability vectors), so the image is an exact barycentre."""
    clf = obj["classifiers"][m]
    if isinstance(clf, bytes):
        clf = pickle.loads(clf)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        prob_fast = clf.predict_proba(h.reshape(1, -1).astype(np.float64))[0][1]
    coupling, Xs, Xt = (np.asarray(obj[k][m], np.float64) for k in ("ot_couplings", "ot_Xs", "ot_Xt"))
    s = 1.0
    if direction == "decrease":
        if prob_fast < 0.5:
            return h, False, prob_fast, s
        i = ((Xs - h) ** 2).sum(1).argmin()
        row = coupling[i]
        s = float(row.sum())
        y = (row / s if normalise_rows else row) @ Xt
    else:
        if prob_fast >= 0.5:
            return h, False, prob_fast, s
        j = ((Xt - h) ** 2).sum(1).argmin()
        col = coupling[:, j]
        y = (col / col.sum()) @ Xs
    return (1 - alpha) * h + alpha * y, True, prob_fast, s


@pytest.fixture(scope="module")
def legacy(tmp_path_factory):
    data = small_data(seed=3)
    obj = build_legacy_dict(data)
    p = tmp_path_factory.mktemp("legacy") / "FM_steering_vecs_OT_speed.pt"
    p.write_bytes(pickle.dumps(obj))
    return data, obj, p


@pytest.mark.parametrize("direction", ["decrease", "increase"])
def test_converted_artifact_applies_like_the_paper(legacy, direction, tmp_path, steermap_bin):
    data, obj, path = legacy
    art = convert_legacy(
        path,
        direction,
        policy_id="lerobot/smolvla_libero",
        policy_type="smolvla",
        store_plan=True,
        created_at="2025-01-01T00:00:00Z",
    )
    validate_deep(art)
    man = art.manifest
    assert man["target"]["hook"] == "model.vlm_with_expert.lm_expert.layers.14" and man["target"]["layer"] == 14
    assert man["feature"]["name"] == "speed" and man["feature"]["q_low"] == obj["low_thresh"]
    st = Steerer(art)
    rng = np.random.default_rng(0)
    n_fired = n_checked = 0
    gaps = []  # decrease: |authors' un-normalised output - converted output|
    for m in range(data.num_steps):
        X = np.asarray(data.hidden[m], np.float32)
        # test points: the stored states themselves and perturbed frames
        pts = np.concatenate([X, X[rng.integers(0, len(X), 100)] + 0.3 * rng.normal(size=(100, X.shape[1]))])
        for h in pts.astype(np.float32):
            ref, fired, p, _ = paper_apply(obj, m, h.astype(np.float64), direction, 0.5, normalise_rows=True)
            if abs(p - 0.5) < 6e-3:  # libsvm's iterative pairwise coupling is within ~5e-3 of the sigmoid
                continue
            out, steered = st.apply(m, h[None], 1, 0.5)
            n_checked += 1
            assert bool(steered) == fired
            if fired:
                n_fired += 1
                # NN on f32 stored sources = the authors' NN; images exact barycentres of the
                # row-normalised coupling (f32 storage: ~1e-7 relative at |values| < 10)
                np.testing.assert_allclose(out[0], ref, rtol=0, atol=1e-5)
                if direction == "decrease":
                    raw, _, _, s = paper_apply(obj, m, h.astype(np.float64), direction, 0.5)
                    # the authors' rule uses the un-normalised row: its output differs by
                    # alpha (s - 1) times the barycentre, exactly
                    bary = (ref - 0.5 * h) / 0.5
                    np.testing.assert_allclose(raw - out[0], 0.5 * (s - 1) * bary, rtol=0, atol=1e-5)
                    gaps.append(np.abs(raw - out[0]).max())
    assert n_fired > 20 and n_checked > 300
    if direction == "decrease":  # numItermax=100 leaves the low-rank Dykstra unconverged: rows sum != 1
        assert max(gaps) > 1e-3, max(gaps)
    # the converted artifact reaches the Rust runtime too: validate --deep, apply = reference
    rust_cross_check(steermap_bin, art, tmp_path, data.hidden)


def test_classifiers_as_pickled_bytes(tmp_path):
    data = small_data(seed=4, num_steps=1)
    obj = build_legacy_dict(data, numItermax=30, classifiers_as_bytes=True)
    p = tmp_path / "FM_steering_vecs_OT_eef_height_displacement.pt"
    p.write_bytes(pickle.dumps(obj))
    art = convert_legacy(p, "increase", policy_id="lerobot/pi05_libero", policy_type="pi05")
    assert art.manifest["feature"]["name"] == "z-displacement"
    assert art.manifest["target"]["tokens"] == list(range(10)) and art.manifest["gate"]["aggregation"] == "majority"


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned > /dev/null",))


def test_restricted_unpickler_refuses_other_globals(tmp_path):
    payload = pickle.dumps({"classifiers": [_Evil()]})
    with pytest.raises(ExportError) as ei:
        restricted_loads(payload)
    assert ei.value.code == "unsafe_pickle" and "system" in ei.value.message
    p = tmp_path / "evil.pt"
    p.write_bytes(payload)
    with pytest.raises(ExportError) as ei:
        load_legacy(p)
    assert ei.value.code == "unsafe_pickle"
    assert issubclass(RestrictedUnpickler, pickle.Unpickler)


def test_legacy_format_errors(tmp_path, legacy):
    _, obj, _ = legacy
    bad = {k: v for k, v in obj.items() if k != "ot_Xt"}
    with pytest.raises(ExportError) as ei:
        convert_legacy(bad, "decrease", policy_id="a", policy_type="smolvla")
    assert ei.value.code == "legacy_format"
    gap = dict(obj, ot_couplings=[obj["ot_couplings"][0], -1])
    art = convert_legacy(gap, "decrease", policy_id="a", policy_type="smolvla", feature="speed")
    assert art.manifest["target"]["num_steps"] == 1
    with pytest.raises(ExportError) as ei:
        convert_legacy(dict(obj, mode="regressor"), "decrease", policy_id="a", policy_type="smolvla", feature="speed")
    assert ei.value.code == "legacy_format"
    with pytest.raises(ExportError) as ei:
        convert_legacy(obj, "decrease", policy_id="a", policy_type="custom", feature="speed")
    assert ei.value.code == "invalid_argument"  # no default hook


def test_torch_file_with_weights_only(tmp_path, legacy):
    torch = require("torch")
    data, obj, _ = legacy
    tobj = dict(obj)
    for k in ("ot_couplings", "ot_Xs", "ot_Xt"):
        tobj[k] = [torch.tensor(np.asarray(v)).float() for v in obj[k]]
    p = tmp_path / "FM_steering_vecs_OT_speed.pt"
    torch.save(tobj, p)
    loaded, fmt = load_legacy(p)
    assert fmt == "torch"
    a_t = convert_legacy(p, "decrease", policy_id="a", policy_type="smolvla")
    a_p = convert_legacy(
        obj,
        "decrease",
        policy_id="a",
        policy_type="smolvla",
        feature="speed",
        feature_definition="sqrt(dx^2+dy^2+dz^2)",
    )
    for k in a_p.tensors:
        np.testing.assert_array_equal(np.asarray(a_t.tensors[k]), np.asarray(a_p.tensors[k]))
    # a torch file holding a disallowed global is refused by weights_only
    torch.save({"x": _Evil()}, tmp_path / "evil.pt")
    with pytest.raises(ExportError) as ei:
        load_legacy(tmp_path / "evil.pt")
    assert ei.value.code == "unsafe_pickle"
