"""cpn_eval.detector: the whole pipeline on analytic TSDFs."""
import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cpn_data.config import Config
from cpn_data.geometry import quat_to_matrix
from cpn_data.gripper import MAX_WIDTH, hand_boxes
from cpn_eval.collision import HandPoints, Obstacles
from cpn_eval.detector import PHASES, Grasp, GraspDetector
from cpn_eval.nms import rotation_distance
from cpn_eval.scorers import AntipodalScorer, RandomScorer, antipodal_quality, make_scorer
from tests.eval.synthetic import box, cube_on_table, grid_for, lying_cylinder, random_scene, ring, tsdf_volume

GRID = grid_for((64, 64, 48))
CFG = Config()


def _hand_min_z(g: Grasp, margin: float) -> float:
    """Lowest world z of the hand's collision boxes (all corners) at the grasp's opening."""
    boxes = hand_boxes(min(g.width + margin, MAX_WIDTH))
    corners = np.array([[b[i, 0], b[j, 1], b[k, 2]] for b in boxes for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    return float((corners @ g.pose[:3, :3].T + g.position)[:, 2].min())


@pytest.mark.parametrize("yaw, view", [(0.0, "all"), (0.5, "top")])
def test_small_cube_grasped_across_a_side_from_above(yaw, view):
    vol = cube_on_table(0.04, GRID, (0.096, 0.096), yaw=yaw, view=view)
    grasps, timings, contacts, _ = GraspDetector(AntipodalScorer(), CFG).detect(vol)
    assert grasps, "no grasp on a 4 cm cube"
    best = grasps[0]
    assert abs(best.width - 0.04) < 0.005
    assert _hand_min_z(best, CFG.gripper.width_margin) > 0.0  # clear of the table
    assert math.degrees(math.acos(min(1.0, -best.approach[2]))) < 45.0  # within 45 deg of straight down
    # the closing axis is horizontal and normal to a side face
    y = quat_to_matrix(best.quaternion)[:, 1]
    side = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    assert abs(y[2]) < 0.1
    assert max(abs(y @ side), abs(np.cross(y, side)[2])) > math.cos(math.radians(10))
    np.testing.assert_allclose(best.position[:2], [0.096, 0.096], atol=0.02)
    assert 0.008 < best.position[2] < 0.04
    for g in grasps:
        assert _hand_min_z(g, CFG.gripper.width_margin) > 0.0 and g.free_points > 0


@pytest.mark.parametrize("scorer", ["antipodal", "random"])
def test_wide_cube_gives_no_grasp(scorer):
    vol = cube_on_table(0.12, GRID, (0.096, 0.096))
    grasps, timings, contacts, _ = GraspDetector(make_scorer(scorer), CFG).detect(vol)
    assert grasps == [] and len(contacts) == 0
    assert all(timings[p] > 0 for p in PHASES)


@pytest.fixture(scope="module")
def clutter_shapes():
    return random_scene(6, np.random.default_rng(3), GRID, view="top")


@pytest.fixture(scope="module")
def clutter(clutter_shapes):
    return clutter_shapes[0]


def test_best_grasps_hold_against_the_true_geometry(clutter_shapes):
    vol, shapes = clutter_shapes
    true_sd = lambda p: np.minimum.reduce([p[..., 2]] + [s(p) for s in shapes])  # noqa: E731
    broad = dataclasses.replace(CFG, detect=dataclasses.replace(CFG.detect, top_fraction=1.0, max_top_pairs=10 ** 6,
                                                                min_poses=300))
    grasps = GraspDetector(AntipodalScorer(), CFG).detect(vol).grasps[:1] + \
        GraspDetector(AntipodalScorer(), broad).detect(vol).grasps
    assert len(grasps) >= 6
    hand = HandPoints(CFG.detect.collision_spacing)
    for g in grasps:
        y = g.pose[:3, 1]
        p1, p2 = g.position - 0.5 * g.width * y, g.position + 0.5 * g.width * y
        assert np.abs(true_sd(np.stack([p1, p2]))).max() < 0.003  # both contacts on a real surface
        pts = hand.at_opening(min(g.width + CFG.gripper.width_margin, MAX_WIDTH)) @ g.pose[:3, :3].T + g.position
        assert true_sd(pts).min() > -0.003  # the hand stays out of every object and the table (to a voxel)


def test_returned_grasps_are_not_duplicates(clutter):
    cfg = dataclasses.replace(CFG, detect=dataclasses.replace(CFG.detect, top_fraction=1.0, max_top_pairs=10 ** 6,
                                                                min_poses=300))
    grasps = GraspDetector(RandomScorer(0), cfg).detect(clutter).grasps
    assert len(grasps) > 3
    pos = np.array([g.position for g in grasps])
    rot = np.array([g.pose[:3, :3] for g in grasps])
    close = (np.linalg.norm(pos[:, None] - pos[None], axis=-1) < cfg.detect.nms_radius) & \
        (rotation_distance(rot, rot) < math.radians(cfg.detect.nms_angle))
    np.fill_diagonal(close, False)
    assert not close.any()
    scores = [g.score for g in grasps]
    assert scores == sorted(scores, reverse=True)


class _ConstantScorer:
    """A stand-in model: the pipeline must accept any object with ``name`` and ``score``."""

    name = "constant"

    def score(self, tsdf, contacts):
        return torch.full((len(contacts),), 0.5)


@pytest.mark.parametrize("scorer", [AntipodalScorer(), RandomScorer(1), _ConstantScorer()])
def test_every_scorer_runs_the_same_pipeline(clutter, scorer):
    grasps, timings, contacts, _ = GraspDetector(scorer, CFG).detect(clutter)
    assert len(contacts) > 100 and grasps
    assert set(timings) == set(PHASES) | {"total"}
    assert all(timings[p] > 0 for p in PHASES)
    assert timings["total"] >= sum(timings[p] for p in PHASES) * 0.99
    for g in grasps:
        assert 0.0 <= g.score <= 1.0 and 0.01 <= g.width <= 0.08
        assert g.approach[2] <= CFG.detect.max_approach_z + 1e-6
        np.testing.assert_allclose(np.linalg.det(g.pose[:3, :3]), 1.0, atol=1e-6)


def test_each_grasp_carries_its_pairs_normal_quality(clutter):
    """Grasp.quality is the antipodal quality of the TSDF normals of the pair it came from, whatever the scorer."""
    grasps, _, contacts, _ = GraspDetector(RandomScorer(3), CFG).detect(clutter)
    quality = antipodal_quality(contacts).numpy()
    ends = torch.stack([contacts.p1, contacts.p2], dim=1).numpy()  # (N, 2, 3)
    assert len(grasps) > 5
    for g in grasps:
        pick = int(np.argmin(np.abs(ends - g.contacts[None]).sum(axis=(1, 2))))
        assert g.quality == pytest.approx(float(quality[pick]), abs=1e-6)
    assert len({round(g.quality, 3) for g in grasps}) > 1  # not one constant
    # the antipodal scorer's score is that quality
    for g in GraspDetector(AntipodalScorer(), CFG).detect(clutter).grasps:
        assert g.quality == pytest.approx(g.score, abs=1e-6)


def test_random_scorer_is_repeatable(clutter):
    a = GraspDetector(RandomScorer(7), CFG).detect(clutter).grasps
    b = GraspDetector(RandomScorer(7), CFG).detect(clutter).grasps
    assert [g.to_dict() for g in a] == [g.to_dict() for g in b]


def test_grasp_dict_round_trip():
    g = Grasp(np.array([0.1, 0.2, 0.03]), np.array([0.0, 1.0, 0.0, 0.0]), 0.04, 0.9)
    d = g.to_dict()
    assert set(d) == {"position", "quaternion", "width", "score", "contacts"}
    np.testing.assert_allclose(d["contacts"], [[0.1, 0.18, 0.03], [0.1, 0.22, 0.03]], atol=1e-12)  # p1 -> p2 along y
    h = Grasp.from_dict(d)
    np.testing.assert_allclose(h.pose, g.pose)
    np.testing.assert_allclose(h.contacts, d["contacts"])
    deep = Grasp(g.position, g.quaternion, 0.04, 0.9, contacts=np.array([[0.1, 0.22, 0.025], [0.1, 0.18, 0.025]]))
    np.testing.assert_allclose(Grasp.from_dict(deep.to_dict()).contact_points, deep.contacts)
    assert Grasp.from_dict({k: d[k] for k in ("position", "quaternion", "width", "score")}).contacts is None
    np.testing.assert_allclose(g.approach, [0.0, 0.0, -1.0], atol=1e-12)  # pi about y: z points down


def test_detection_never_loads_the_simulator():
    code = ("import sys, numpy as np; from tests.eval.synthetic import cube_on_table, grid_for;"
            "from cpn_data.config import Config; from cpn_eval.detector import GraspDetector;"
            "from cpn_eval.scorers import AntipodalScorer;"
            "vol = cube_on_table(0.04, grid_for((48, 48, 32)), (0.072, 0.072));"
            "GraspDetector(AntipodalScorer(), Config()).detect(vol);"
            "assert 'pybullet' not in sys.modules, 'pybullet imported'")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[2])


def test_torch_input_gives_the_same_grasps():
    vol = cube_on_table(0.04, GRID, (0.096, 0.096))
    as_torch = type(vol)(torch.from_numpy(vol.tsdf), vol.grid, vol.truncation)
    a = GraspDetector(AntipodalScorer(), CFG).detect(vol).grasps
    b = GraspDetector(AntipodalScorer(), CFG).detect(as_torch).grasps
    assert [g.to_dict() for g in a] == [g.to_dict() for g in b]


LOW_OBJECTS = {
    "box 14 mm": box((0.096, 0.096, 0.007), (0.05, 0.03, 0.014), yaw=0.3),
    "cylinder 12 mm lying": lying_cylinder((0.096, 0.096, 0.006), 0.006, 0.12, yaw=0.4),
    "tape ring 25 mm": ring((0.096, 0.096, 0.0125), 0.035, 0.022, 0.025),
}


@pytest.mark.parametrize("name", list(LOW_OBJECTS))
@pytest.mark.parametrize("view", ["all", "top"])
def test_low_objects_are_grasped_with_the_fingertips_clear_of_the_table(name, view):
    shape = LOW_OBJECTS[name]
    vol = tsdf_volume([shape], GRID, view=view)
    det = GraspDetector(AntipodalScorer(), CFG)
    grasps = det.detect(vol).grasps
    assert grasps, f"no grasp on the {name}"
    max_depth = det._hand(torch.device("cpu"))[1].max_depth
    for g in grasps:
        contacts = g.contact_points
        assert np.abs(shape(contacts)).max() < 0.003  # on the object
        assert _hand_min_z(g, CFG.gripper.width_margin) > 0.0  # fingertips (and all the hand) above the table
        local = (contacts - g.position) @ g.pose[:3, :3]  # TCP frame
        np.testing.assert_allclose(local[:, [0]], 0.0, atol=1e-6)  # on a line parallel to the closing axis ...
        np.testing.assert_allclose(local[:, 2], local[0, 2], atol=1e-6)
        assert -1e-6 <= local[0, 2] <= max_depth + 1e-6  # ... at the grasp depth, within the pads
        np.testing.assert_allclose(abs(local[1, 1] - local[0, 1]), g.width, rtol=1e-6)
    assert any((g.contact_points.mean(axis=0) - g.position) @ g.approach > 0.001 for g in grasps[:3]) or \
        name == "tape ring 25 mm"  # the lowest ones need a grasp depth


def _best_match(grasp, grasps):
    """(distance m, angle deg) of the grasp in ``grasps`` nearest to ``grasp`` in pose."""
    rot = np.array([g.pose[:3, :3] for g in grasps])
    angle = np.degrees(rotation_distance(grasp.pose[None, :3, :3], rot)[0])
    dist = np.linalg.norm(np.array([g.position for g in grasps]) - grasp.position, axis=-1)
    i = int(np.argmin(dist + 0.01 * angle / 15.0))
    return dist[i], angle[i]


def test_speckle_in_free_space_keeps_the_clean_grasps(clutter):
    clean = GraspDetector(AntipodalScorer(), CFG).detect(clutter)
    free = np.flatnonzero(clutter.tsdf > 0)
    best_kept, top3_kept = 0, 0
    for seed in range(5, 11):  # six random draws of 3 % never-observed free voxels
        tsdf = clutter.tsdf.copy()
        tsdf.flat[np.random.default_rng(seed).choice(free, int(0.03 * len(free)), replace=False)] = -1.0
        noisy_vol = type(clutter)(tsdf, clutter.grid, clutter.truncation)
        noisy = GraspDetector(AntipodalScorer(), CFG).detect(noisy_vol)
        assert noisy.counts["speckle"] > 0.9 * 0.03 * len(free)
        assert noisy.grasps and abs(noisy.counts["pairs"] - clean.counts["pairs"]) < 0.1 * clean.counts["pairs"]
        found = [_best_match(g, noisy.grasps) for g in clean.grasps[:3]]
        kept = [d < 0.01 and a < 15.0 for d, a in found]
        best_kept += kept[0]
        top3_kept += any(kept)
        if seed == 5:
            found = [_best_match(g, noisy.grasps) for g in clean.grasps]
            assert np.mean([d < 0.01 and a < 15.0 for d, a in found]) > 0.5
    # the clean best grasp (scores within 1e-3 of its runners-up) in half the draws, one of the three best in 5 of 6
    assert best_kept >= 3 and top3_kept >= 5
    # every unknown voxel occupied (no speckle, nothing far enough to be doubtful): few poses left
    strict = GraspDetector(AntipodalScorer(), dataclasses.replace(CFG, detect=dataclasses.replace(
        CFG.detect, speckle_unknown=0.0, doubt_distance=1.0)))
    assert strict.detect(noisy_vol).counts["free_poses"] < 0.2 * noisy.counts["free_poses"]


def test_a_tray_wall_blocks_approaches_through_it():
    from cpn_data.simulation import Tray

    vol = cube_on_table(0.04, GRID, (0.03, 0.096), yaw=0.0)  # 1 cm from the tray's -x wall
    walls = Tray((0.096, 0.096), 0.192, 0.1, 70.0, 0.01).walls()
    obstacles = Obstacles(walls)
    hand = HandPoints(CFG.detect.collision_spacing)
    broad = dataclasses.replace(CFG, detect=dataclasses.replace(CFG.detect, min_poses=400))

    def in_walls(g):
        pts = hand.at_opening(min(g.width + CFG.gripper.width_margin, MAX_WIDTH)) @ g.pose[:3, :3].T + g.position
        return int(obstacles.count(torch.as_tensor(pts[None], dtype=torch.float32))[0])

    blind = GraspDetector(AntipodalScorer(), broad).detect(vol).grasps
    seen = GraspDetector(AntipodalScorer(), broad).detect(vol, obstacles=walls).grasps
    assert any(in_walls(g) > 0 for g in blind)  # the walls lie outside the grid: blind, the hand goes through
    assert seen and all(in_walls(g) == 0 for g in seen)
    # closing across x (towards the wall) needs a finger between cube and wall: gone; along y stays
    assert any(abs(g.pose[0, 1]) > 0.9 for g in blind) and all(abs(g.pose[0, 1]) < 0.9 for g in seen)


def test_clear_grasps_come_first_and_keep_the_hand_millimetres_from_every_object():
    """A fused surface lies a voxel or so inside the true one: poses with hand points within the clearance of
    blocked space rank after the clear ones, and the clear ones keep the fingers off the true surfaces."""
    hand = HandPoints(0.0025)  # denser than the detector's own points
    gaps = {0.0: [], CFG.detect.clearance: []}
    for clearance in gaps:
        d = dataclasses.replace(CFG.detect, top_fraction=1.0, max_top_pairs=10 ** 6, min_poses=300,
                                clearance=clearance)
        for seed in (3, 5):
            vol, shapes = random_scene(6, np.random.default_rng(seed), GRID, view="top")
            grasps = GraspDetector(AntipodalScorer(), dataclasses.replace(CFG, detect=d)).detect(vol).grasps
            near = [g.near_points > 0 for g in grasps]
            assert near == sorted(near)  # clear grasps first
            if clearance == 0:
                assert not any(near)
            for g in grasps:
                if g.near_points == 0:
                    pts = hand.at_opening(min(g.width + CFG.gripper.width_margin, MAX_WIDTH)) @ g.pose[:3, :3].T
                    gaps[clearance].append(np.minimum.reduce([s(pts + g.position) for s in shapes]).min())
    assert CFG.detect.clearance == 0.0045
    assert len(gaps[0.0]) >= 8 and len(gaps[CFG.detect.clearance]) >= 8
    assert min(gaps[0.0]) < 0.001  # without it a finger passes within a millimetre of an object (or into it)
    assert min(gaps[CFG.detect.clearance]) > 0.003


def test_min_quality_sends_pairs_with_slanted_normals_last(clutter):
    """With detect.min_quality, a random scorer's grasps come only from pairs whose normals lie on the line."""
    vol = clutter
    q = 0.95
    gated = dataclasses.replace(CFG, detect=dataclasses.replace(CFG.detect, min_quality=q))

    def qualities(cfg):
        grasps, _, contacts, _ = GraspDetector(RandomScorer(seed=5), cfg).detect(vol)
        quality = antipodal_quality(contacts).numpy()
        ends = torch.stack([contacts.p1, contacts.p2], dim=1).numpy()  # (N, 2, 3)
        pick = [int(np.argmin(np.abs(ends - g.contacts[None]).sum(axis=(1, 2)))) for g in grasps]
        return quality[pick], int((quality >= q).sum())

    plain, _ = qualities(CFG)
    kept, passing = qualities(gated)
    assert passing > CFG.detect.max_top_pairs  # enough pairs pass to fill every top pair
    assert len(kept) > 0 and (kept >= q).all()
    assert (plain < q).any()  # without it, random scores do pick such pairs


def test_level_quality_sends_only_slanted_level_ray_pairs_last(clutter):
    """detect.level_quality gates the pairs of level rays only: a scorer that prefers them loses them to the
    other pairs, which keep their own order whatever their quality."""
    vol = clutter
    q = 0.95

    class Scorer:  # level-ray pairs first (or last), the rest at random
        name = "level_first"

        def __init__(self, level_weight):
            self.level_weight = level_weight

        def score(self, tsdf, contacts):
            noise = torch.rand(len(contacts), generator=torch.Generator().manual_seed(7))
            return (self.level_weight * contacts.level.float() + noise) / 2.0

    def detect(level_weight, cfg):
        grasps, _, contacts, _ = GraspDetector(Scorer(level_weight), cfg).detect(vol)
        ends = torch.stack([contacts.p1, contacts.p2], dim=1).numpy()  # (N, 2, 3)
        pick = [int(np.argmin(np.abs(ends - g.contacts[None]).sum(axis=(1, 2)))) for g in grasps]
        return grasps, contacts.level.numpy()[pick], contacts

    grasps, level, contacts = detect(1.0, CFG)
    assert len(level) > 0 and level.all()  # without it, the preferred level pairs make every grasp
    assert int(contacts.level.sum()) > 20 and (antipodal_quality(contacts)[contacts.level] < q).all()
    axis = contacts.u2 - contacts.u1  # the flag marks the level rays of low vertices
    assert (axis[contacts.level, 2].abs() < 1e-4).all() and (contacts.p1[contacts.level, 2] < CFG.detect.low_height).all()
    gated = dataclasses.replace(CFG, detect=dataclasses.replace(CFG.detect, level_quality=q))
    grasps, level, _ = detect(1.0, gated)
    assert len(level) > 0 and not level.any()  # every level pair is under q here, so none is picked ...
    last, _, _ = detect(-2.0, CFG)  # ... and the rest are the grasps of the same random order without them
    assert [g.to_dict() for g in grasps] == [g.to_dict() for g in last]
    assert (antipodal_quality(contacts)[~contacts.level] < q).sum() > 100  # plenty of other pairs are under q
    soft = dataclasses.replace(CFG, detect=dataclasses.replace(CFG.detect, level_quality=q, quality_penalty=0.25))
    _, level, _ = detect(1.0, soft)  # level pairs lose a quarter of their score: the best of them still go on
    assert level.any() and not level.all()


class _LeftFirst:
    """Antipodal quality, plus 1 for the pairs left of x = 0.096 m: the cube there outranks every other pair."""

    name = "left_first"

    def score(self, tsdf, contacts):
        return 0.5 * (antipodal_quality(contacts) + (contacts.p1[:, 0] < 0.096).float())


def test_max_checked_pairs_goes_down_the_ranking_while_no_pose_is_free():
    # two 4 cm cubes; a known obstacle hangs over the left one, so its pairs, ranked first, have no free pose
    vol = tsdf_volume([box((0.04, 0.096, 0.02), (0.04, 0.04, 0.04)), box((0.15, 0.096, 0.02), (0.04, 0.04, 0.04))],
                      GRID)
    over_left = np.eye(4)
    over_left[:3, 3] = (-0.05, 0.096, 0.2)
    roof = [(over_left, np.array([0.135, 0.3, 0.155]))]  # x up to 0.085 m, z from 0.045 m
    detector = lambda cfg: GraspDetector(_LeftFirst(), cfg)  # noqa: E731
    deeper = lambda n: dataclasses.replace(CFG, detect=dataclasses.replace(CFG.detect, max_checked_pairs=n))  # noqa

    plain = detector(deeper(0)).detect(vol, obstacles=roof)  # off: only the top k pairs
    left = int((plain.contacts.p1[:, 0] < 0.096).sum())
    k = plain.counts["top_pairs"]
    assert left > 3 * k and plain.counts["free_poses"] == 0 and plain.grasps == []
    short = detector(deeper(2 * k)).detect(vol, obstacles=roof)  # not deep enough to leave the left cube
    assert short.grasps == [] and short.counts["top_pairs"] == 2 * k and short.counts["poses"] > plain.counts["poses"]
    found = detector(deeper(10 ** 6)).detect(vol, obstacles=roof)
    assert found.grasps and all(g.position[0] > 0.096 for g in found.grasps)  # the right cube's
    assert left < found.counts["top_pairs"] <= left + k < len(found.contacts)  # it stops at the first free pose
    assert found.counts["free_poses"] > 0
    assert left + k <= CFG.detect.max_checked_pairs  # the default profile searches this deep
    default = detector(CFG).detect(vol, obstacles=roof)
    assert [g.to_dict() for g in default.grasps] == [g.to_dict() for g in found.grasps]
    # a detection whose top pairs have a free pose is the same with the setting off
    free = GraspDetector(AntipodalScorer(), deeper(0)).detect(vol)
    same = GraspDetector(AntipodalScorer(), deeper(10 ** 6)).detect(vol)
    assert [g.to_dict() for g in free.grasps] == [g.to_dict() for g in same.grasps]
    assert free.counts == same.counts


def test_thin_pairs_are_the_fallback_when_no_other_pair_is_free():
    """detect.thin_height (README "Thin objects"): a 9 mm stick lying alone gets a grasp across it only with the
    setting; beside a 4 cm cube a 9 mm plate's short pairs change nothing, not even the random scores, since the
    other pairs have free poses."""
    thin_cfg = dataclasses.replace(CFG, detect=dataclasses.replace(CFG.detect, thin_height=0.008))
    paper = dataclasses.replace(CFG, detect=dataclasses.replace(CFG.detect, thin_height=0.0))
    stick = box((0.06, 0.096, 0.0045), (0.009, 0.04, 0.009))
    alone = tsdf_volume([stick], GRID, view="top")
    assert GraspDetector(AntipodalScorer(), paper).detect(alone).grasps == []
    grasps, _, contacts, counts = GraspDetector(AntipodalScorer(), thin_cfg).detect(alone)
    assert grasps and counts["thin_fallback"] == 1 and counts["thin_pairs"] == int(contacts.thin.sum()) >= 5
    assert all(g.width < CFG.detect.ray_min and abs(g.position[0] - 0.06) < 0.01 for g in grasps)
    # a 2 cm tall plate 9 mm thick, whose thin pairs lie among the others, beside the cube
    plate = box((0.05, 0.096, 0.01), (0.009, 0.04, 0.02))
    beside = tsdf_volume([plate, box((0.13, 0.096, 0.02), (0.04, 0.04, 0.04))], GRID, view="top")
    for scorer in (AntipodalScorer, lambda: RandomScorer(seed=3)):  # random draws only for the pairs it scores
        with_thin = GraspDetector(scorer(), thin_cfg).detect(beside)
        without = GraspDetector(scorer(), paper).detect(beside)
        assert with_thin.counts["thin_pairs"] >= 5 and with_thin.counts["thin_fallback"] == 0 and without.grasps
        assert [g.to_dict() for g in with_thin.grasps] == [g.to_dict() for g in without.grasps]
