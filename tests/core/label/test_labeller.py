from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from harvestcli.core.errors import InputError
from harvestcli.core.label import Labeller, default_model_path, load_model, save_model
from harvestcli.core.label.centres import find_candidates, level_candidates
from harvestcli.core.label.features import FEATURE_DIM, pyramid_features
from harvestcli.core.label.fit import load_seed
from harvestcli.core.label.model import FILTER_NAME
from harvestcli.core.label.refine import disc_template, ncc_at, refine_box
from harvestcli.core.label.scoring import box_iou
from tests.core.label.conftest import disc_image, write_seed  # noqa: E402


def _disc_map(size: int, discs: list[tuple[float, float, float]]) -> np.ndarray:
    yy, xx = np.mgrid[:size, :size]
    out = np.zeros((size, size), np.float32)
    for cx, cy, r in discs:
        out[(xx - cx) ** 2 + (yy - cy) ** 2 <= r * r] = 1.0
    return out


def test_features_dense_per_level():
    img = disc_image([(100, 100, 30)], size=256)
    feats = pyramid_features(img, window_px=6)
    assert [f.shape for f in feats] == [(64, 64, FEATURE_DIM), (32, 32, FEATURE_DIM), (16, 16, FEATURE_DIM)]
    assert all(np.isfinite(f).all() for f in feats)
    ccv = feats[0][..., :30]
    assert np.allclose(ccv.sum(axis=2), 1.0, atol=1e-4)  # every window pixel is in exactly one colour bin


def test_likelihoods_normalised_and_disc_is_apple(fitted_model):
    img = disc_image([(160, 160, 30)], seed=7)
    feats = pyramid_features(img, window_px=fitted_model.params.window_px)
    lik = fitted_model.pixels.likelihoods(feats[0])
    assert lik.min() >= 0.0 and lik.max() <= 1.0
    assert np.allclose(lik.sum(axis=2), 1.0, atol=1e-5)  # normalised over the classes
    fg = fitted_model.pixels.apple_map(feats[0])
    assert fg[40, 40] > 0.3  # the disc's centre (1/4 level)
    assert (fg[:8, :8] == 0).all()  # green noise far from it


def test_a_drawn_disc_is_found(fitted_model):
    img = disc_image([(150, 170, 30)], seed=11)
    labels = Labeller(fitted_model, use_filter=False).label(img, min_score=0.0)
    assert labels, "no label for a clear disc"
    iou = box_iou(np.array([labels[0].box_xyxy]), np.array([[120, 140, 180, 200]]))[0, 0]
    assert iou > 0.6
    assert -1.0 <= labels[0].score <= 1.0


def test_two_touching_discs_give_two_centres():
    fg = _disc_map(64, [(22, 32, 10), (40, 32, 10)])  # touching, one patch
    cands = level_candidates(fg, scale=4, level=0, area_range=(50, 2000))
    centres = np.array([(c.cx / 4 - 0.5, c.cy / 4 - 0.5) for c in cands if c.r / 4 < 14])
    for true in ((22, 32), (40, 32)):
        assert np.min(np.hypot(*(centres - true).T)) < 3.0, (true, centres)


def test_patches_outside_the_size_band_are_dropped():
    # band 250..2000 full-res px at 1/4 = 15.6..125 level px: r=1.5 (7 px) and r=9 (~250 px) go, r=5 (~80) stays
    fg = _disc_map(64, [(10, 10, 1.5), (40, 40, 5), (14, 46, 9)])
    cands = find_candidates([fg], scales=(4,), patch_area_px=(250, 2000), image_size_wh=(256, 256))
    assert cands and all(abs(c.cx - 162) < 8 and abs(c.cy - 162) < 8 for c in cands)


def test_patch_band_grows_to_the_seed_fruit_sizes():
    from harvestcli.core.label.fit import SeedImage, learned_patch_band

    def seed(side: float) -> SeedImage:
        boxes = np.array([[0, 0, side, side]] * 20, float)
        return SeedImage(key="x", image=np.zeros((8, 8, 3), np.uint8), boxes_xyxy=boxes, other_boxes={})

    assert learned_patch_band([seed(30)], (250.0, 2000.0)) == (250.0, 2000.0)  # 900 px fruit: the thesis's band
    assert learned_patch_band([seed(80)], (250.0, 2000.0)) == (250.0, 6400.0)  # closer photos: up to their size
    assert learned_patch_band([], (250.0, 2000.0)) == (250.0, 2000.0)


def test_ncc_refinement_recovers_shift_and_scale():
    fg = _disc_map(96, [(50, 44, 12)])  # a fruit of 24 map pixels
    true = (38 * 4, 32 * 4, 62 * 4, 56 * 4)
    guess = (34 * 4, 35 * 4, 55 * 4, 56 * 4)  # shifted by (-4, +3) and 0.875x the size
    box, score = refine_box(fg, guess, disc_template(), map_scale=4)
    assert score > 0.9
    assert box_iou(np.array([box]), np.array([true]))[0, 0] > 0.85
    assert box_iou(np.array([guess]), np.array([true]))[0, 0] < 0.6


def test_ncc_at_a_box_is_highest_on_the_fruit():
    fg = _disc_map(96, [(50, 44, 12)])
    true = (38 * 4, 32 * 4, 62 * 4, 56 * 4)
    on = ncc_at(fg, true, disc_template(), map_scale=4)
    off = ncc_at(fg, (34 * 4, 35 * 4, 55 * 4, 56 * 4), disc_template(), map_scale=4)
    assert on > 0.9 and off < on - 0.2
    assert ncc_at(np.zeros((96, 96), np.float32), true, disc_template(), map_scale=4) == 0.0


def test_save_load_round_trip_without_pickle(fitted_model, tmp_path):
    npz = save_model(fitted_model, tmp_path / "m")
    assert (tmp_path / "m" / "labeller.json").is_file()
    with zipfile.ZipFile(npz) as z:  # plain .npy arrays, none of dtype object
        assert all(n.endswith(".npy") for n in z.namelist())
    with np.load(npz, allow_pickle=False) as z:
        assert "template" in z.files
    back = load_model(tmp_path / "m")
    img = disc_image([(150, 170, 30)], seed=11)
    a = Labeller(fitted_model, use_filter=False).label(img, min_score=0.0)
    b = Labeller(back, use_filter=False).label(img, min_score=0.0)
    assert [x.box_xyxy for x in a] == [x.box_xyxy for x in b]
    assert back.score_threshold == fitted_model.score_threshold


def test_model_from_another_version_is_input_error(fitted_model, tmp_path):
    save_model(fitted_model, tmp_path)
    meta = json.loads((tmp_path / "labeller.json").read_text())
    meta["version"] = 99
    (tmp_path / "labeller.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="version 99"):
        load_model(tmp_path)
    with pytest.raises(InputError, match="no such labeller model"):
        load_model(tmp_path / "nothing")


def test_seed_without_boxes_or_with_boxes_outside(tmp_path):
    with pytest.raises(InputError, match="no apple boxes"):
        load_seed(write_seed(tmp_path / "a", boxes=False))
    path = write_seed(tmp_path / "b")
    data = json.loads(path.read_text())
    data["annotations"][2]["bbox"] = [300, 300, 80, 80]
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match=r"annotations\[2\].*outside"):
        load_seed(path)
    with pytest.raises(InputError, match="no such file"):
        load_seed(tmp_path / "missing.json")


def test_filter_trains_saves_and_loads_weights_only(tmp_path):
    torch = pytest.importorskip("torch")
    from harvestcli.core.label import FitConfig, fit

    model = fit(write_seed(tmp_path / "s"), config=FitConfig(n_other=3, filter_epochs=2))
    assert model.filter_state is not None
    save_model(model, tmp_path / "m")
    state = torch.load(tmp_path / "m" / FILTER_NAME, weights_only=True)
    assert all(isinstance(v, torch.Tensor) for v in state.values())
    labels = Labeller(load_model(tmp_path / "m"), use_filter=True).label(disc_image([(150, 170, 30)], seed=3),
                                                                         min_score=-1.0)
    assert all(lab.fruit_prob is not None for lab in labels)


def test_default_model_ships_and_labels_a_real_tile(shared_data):
    from harvestcli.core.io.images import read_color

    model = load_model(default_model_path())
    assert model.has_filter
    tile = shared_data / "orchard-rgb" / "applebbch81-dev" / "images" / "DSC_1042_17kv1r16k_0.jpg"
    labels = Labeller(model, use_filter=False).label(read_color(tile))
    assert labels and all(0 <= lab.box_xyxy[0] < lab.box_xyxy[2] <= 640 for lab in labels)


def test_fit_threshold_and_figures_come_from_core_metrics():
    from harvestcli.core.label.scoring import best_threshold, detection_metrics

    gt = [np.array([[10, 10, 50, 50], [100, 100, 140, 140]], float)]
    pred = [np.array([[12, 10, 52, 50], [100, 100, 140, 140], [200, 200, 240, 240]], float)]
    scores = [np.array([0.9, 0.6, 0.3])]
    thr, f1 = best_threshold(pred, scores, gt, sizes_wh=[(320, 320)])
    assert (thr, f1) == (pytest.approx(0.35), pytest.approx(1.0))  # drops only the unmatched 0.3 box
    m = detection_metrics(pred, scores, gt, sizes_wh=[(320, 320)], conf_thr=0.0)
    assert m["f1"] == pytest.approx(2 * 2 / (3 + 2)) and m["tp"] == 2
    assert box_iou(pred[0][:1], gt[0][:1])[0, 0] == pytest.approx(1520 / 1680)


def test_box_deltas_round_trip():
    pytest.importorskip("torch")
    from harvestcli.core.label.roi_filter import apply_deltas, box_deltas

    boxes = np.array([[10, 20, 50, 40], [100, 100, 130, 160]], float)
    targets = np.array([[14, 18, 58, 44], [95, 110, 125, 150]], float)
    d = box_deltas(boxes, targets)
    assert d[0, 0] == pytest.approx(6 / 40) and d[0, 2] == pytest.approx(np.log(44 / 40))
    assert np.allclose(apply_deltas(boxes, d), targets)


def test_roi_head_moves_a_shifted_box_onto_its_disc(tmp_path):
    """The ROI head, trained on the constructed seed, regresses a box a third of a disc off towards the disc and
    tells a disc from the background."""
    pytest.importorskip("torch")
    from harvestcli.core.label import FitConfig, fit
    from harvestcli.core.label.roi_filter import RoiFilter

    model = fit(write_seed(tmp_path / "s"), config=FitConfig(n_other=3, filter_epochs=15))
    head = RoiFilter(model.filter_state)
    image = disc_image([(150, 160, 28), (60, 250, 24)], seed=7)
    truth = np.array([[122, 132, 178, 188]], float)
    shifted = truth + np.array([18, -14, 18, -14])
    probs, moved = head.predict(image, np.concatenate([shifted, [[230, 40, 280, 90]]]))
    assert box_iou(shifted, truth)[0, 0] < 0.4 and box_iou(moved[:1], truth)[0, 0] > 0.6
    assert probs[0] > 0.5 > probs[1]


def test_fast_max_pool_equals_max_pool2d():
    torch = pytest.importorskip("torch")
    from harvestcli.core.label.roi_filter import MaxPool2x2

    pool = MaxPool2x2().eval()
    for shape in [(3, 4, 32, 32), (2, 1, 7, 9)]:
        x = torch.randn(*shape)
        assert torch.equal(pool(x), torch.nn.functional.max_pool2d(x, 2))
    assert pool.train().training and torch.equal(pool(x), torch.nn.functional.max_pool2d(x, 2))
