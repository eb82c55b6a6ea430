"""Pictures from a replayed bag (`osp render`), and the bird's-eye map of a cloud."""

import numpy as np
import pytest
from PIL import Image

from msg_fixtures.make_fixtures import DEFAULT_OUT, DEFAULT_SCALE
from osp_model.checkpoint import load_model
from osp_model.classes import FREE, PALETTE
from osp_model.shipped import default_checkpoint
from osp_model.viz import ERROR_COLOURS
from osp_ros.cli import main as osp_main
from osp_ros.tools.render import bev_from_points

from helpers.bags import make_checkpoint, write_params

pytestmark = [pytest.mark.slow]


def test_bev_from_points_paints_each_points_own_cell_size_and_keeps_the_highest():
    # The node's default PoIs: a 0.8 m grid on every other 0.4 m cell centre, so each point
    # covers its own 0.4 m cell and the next one along x and y.
    xyz = np.array([[0.2, 0.2, 0.0], [0.2, 0.2, 0.8], [1.0, 0.2, 0.0], [1.0, 1.0, 0.0]], np.float32)
    labels = np.array([11, 4, 13, 16], np.uint8)
    bev = bev_from_points(xyz, labels)
    i = j = 100  # the cell [0, 0.4) x [0, 0.4)
    assert bev.shape == (200, 200)
    assert (bev[i : i + 2, j : j + 2] == 4).all()  # the car above the road wins
    assert (bev[i + 2 : i + 4, j : j + 2] == 13).all()
    assert (bev[i + 2 : i + 4, j + 2 : j + 4] == 16).all()
    assert (bev == FREE).sum() == 200 * 200 - 12
    # Points of a 0.4 m grid paint one cell each.
    one = bev_from_points(np.array([[0.2, 0.2, 0.0], [0.6, 0.2, 0.0]], np.float32), np.array([7, 8], np.uint8))
    assert one[100, 100] == 7 and one[101, 100] == 8 and (one != FREE).sum() == 2


def test_overlay_tiles_a_rig_of_its_own_names_and_sizes_in_its_order():
    from osp_model.viz import BACKGROUND, NUSCENES_VIEW, overlay_points

    sizes = [(40, 60), (30, 80), (40, 60), (20, 40)]  # mixed, as a robot's cameras may be
    images = [np.full((*hw, 3), 10 * (i + 1), np.uint8) for i, hw in enumerate(sizes)]
    k = np.array([[[20.0, 0, w / 2], [0, 20.0, h / 2], [0, 0, 1]] for h, w in sizes])
    grid = np.asarray(overlay_points(images, ["A", "B", "C", "D"], np.zeros((0, 3)), np.zeros(0, np.uint8), k,
                                     np.stack([np.eye(4)] * 4)))  # fmt: skip
    assert grid.shape == (2 * 40, 3 * 80, 3)  # rows of 3 cells of the largest image
    for i, (h, w) in enumerate(sizes):  # each image whole, bottom-right of its label, in its cell
        y, x = (i // 3) * 40, (i % 3) * 80
        assert (grid[y + h - 1, x + w - 1] == 10 * (i + 1)).all()
        if w < 80:
            assert (grid[y + h - 1, x + w] == BACKGROUND).all()
    six = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]
    tiles = [np.full((40, 60, 3), 10 * (i + 1), np.uint8) for i in range(6)]
    grid = np.asarray(overlay_points(tiles, six, np.zeros((0, 3)), np.zeros(0, np.uint8),
                                     np.stack([k[0]] * 6), np.stack([np.eye(4)] * 6)))  # fmt: skip
    assert grid.shape == (2 * 40, 3 * 60, 3)
    # nuScenes' six as its viewer lays them out: front-left, front, front-right / back-left, back, back-right
    cells = [int(grid[(c // 3) * 40 + 39, (c % 3) * 60 + 59, 0]) for c in range(6)]
    assert cells == [10 * (six.index(n) + 1) for n in NUSCENES_VIEW]


def test_render_a_replayed_bag(tmp_path, capsys):
    ckpt = tmp_path / "m.pt"
    make_checkpoint(ckpt)
    params = write_params(tmp_path / "p.yaml", ckpt)
    out_bag = tmp_path / "replayed"
    copy = [
        a
        for c in ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
        for a in ("--copy", f"/{c}/image_rect_compressed", "--copy", f"/{c}/camera_info")
    ]
    rc = osp_main(
        [
            "replay",
            str(DEFAULT_OUT),
            str(out_bag),
            "--params",
            str(params),
            "--max-sets",
            "1",
            "--no-progress",
            "--copy",
            "/ground_truth/occupancy",
            "--copy",
            "/ground_truth/mask_camera",
            "--copy",
            "/tf_static",  # the extrinsics render takes (auto never assumes the nuScenes rig)
            *copy,
        ]
    )
    assert rc == 0
    capsys.readouterr()
    rc = osp_main(["render", str(out_bag), "--out", str(tmp_path / "pics"), "--prefix", "x"])
    assert rc == 0
    assert "wrote" in capsys.readouterr().out
    bev = np.asarray(Image.open(tmp_path / "pics" / "x_bev.png").convert("RGB"))
    cams = np.asarray(Image.open(tmp_path / "pics" / "x_cameras.png").convert("RGB"))
    assert bev.shape[1] > 2 * 600  # two 600-pixel panels side by side, and a legend
    h, w = round(900 * DEFAULT_SCALE), round(1600 * DEFAULT_SCALE)  # the fixture's image size
    assert cams.shape[:2] == (2 * h, 3 * w)
    colours = {tuple(c) for c in bev.reshape(-1, 3)[::7]}
    # The ground truth's road colour shows in the bird's-eye picture.
    assert tuple(PALETTE[11]) in colours
    # Predicted points are drawn on the camera tiles in class colours.
    pal = {tuple(p) for p in PALETTE[:FREE]}
    assert sum(tuple(c) in pal for c in cams.reshape(-1, 3)[::3]) > 50
    assert bev.shape[1] > 3 * 600  # all PoIs, the masked prediction and the ground truth
    errors = np.asarray(Image.open(tmp_path / "pics" / "x_errors.png").convert("RGB"))
    kinds = {tuple(c) for c in errors.reshape(-1, 3)}
    assert set(ERROR_COLOURS.values()) <= kinds  # a random model makes every kind of error
    view = np.asarray(Image.open(tmp_path / "pics" / "x_3d.png").convert("RGB"))
    assert view.shape == (540, 960, 3) and sum(tuple(c) in pal for c in view.reshape(-1, 3)[::5]) > 500


def test_render_reports_a_bag_without_clouds(tmp_path, capsys):
    rc = osp_main(["render", str(DEFAULT_OUT), "--out", str(tmp_path)])
    assert rc == 2 and "no messages on /occupancy_node/occupancy" in capsys.readouterr().err


def test_render_a_dataset_frame(tmp_path, capsys):
    from osp_model.data.world import generate_split

    generate_split(tmp_path / "data", "val", num_scenes=1, seed=9, scale=0.18, frames_per_scene=1, keyframes_only=True)
    rc = osp_main(
        [
            "render",
            "--data",
            str(tmp_path / "data"),
            "--info",
            "infos_val.json",
            "--index",
            "0",
            "--out",
            str(tmp_path / "pics"),
        ]
    )
    assert rc == 0, capsys.readouterr().err
    assert "occupied points" in capsys.readouterr().out
    bev = np.asarray(Image.open(tmp_path / "pics" / "render_bev.png").convert("RGB"))
    cams = np.asarray(Image.open(tmp_path / "pics" / "render_cameras.png").convert("RGB"))
    h, w = load_model(default_checkpoint())[0].cfg.image_size
    assert cams.shape[:2] == (2 * h, 3 * w)  # the model's input size
    colours = {tuple(c) for c in bev.reshape(-1, 3)}
    assert tuple(PALETTE[11]) in colours  # road, in both panels
    rc = osp_main(
        ["render", "--data", str(tmp_path / "data"), "--index", "5", "--info", "infos_val.json", "--out", str(tmp_path)]
    )
    assert rc == 2 and "outside the 1 samples" in capsys.readouterr().err
    assert osp_main(["render", "--out", str(tmp_path)]) == 2


def test_render_path_argument_is_checked():
    import argparse

    from osp_ros.tools.render import parse_path

    np.testing.assert_array_equal(parse_path("0,0 30,0 50,8.5"), [[0, 0], [30, 0], [50, 8.5]])
    for bad in ("0,0", "0,0 1", "a,b c,d", "0,0 nan,1", ""):
        with pytest.raises(argparse.ArgumentTypeError, match="two or more"):
            parse_path(bad)
