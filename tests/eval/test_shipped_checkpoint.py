"""The checkpoints that ship in assets/: they load and have learned; the default one matches the default profile."""
import dataclasses

import numpy as np
import pytest
import torch

from cpn_data.config import load_config
from cpn_eval.detect import DEFAULT_CHECKPOINT
from cpn_train.checkpoint import load_model
from cpn_train.hand_fit import HandFit
from cpn_train.symmetry import symmetric_scores
from tests.eval.synthetic import cube_on_table


def test_shipped_checkpoint_matches_default_profile():
    model, meta = load_model(DEFAULT_CHECKPOINT)
    cfg = load_config()
    assert meta["model_config"] == cfg.model
    assert meta["tsdf_config"].shape == cfg.tsdf.shape
    assert meta["tsdf_config"].voxel_size == cfg.tsdf.voxel_size
    assert meta["tsdf_config"].truncation == cfg.tsdf.truncation
    # validation over every labelled pair of its held-out scenes, with the torque test in the labels: AP at the
    # data's own class balance (5.7 % positive, the hard mismatched negatives among the rest; chance is 0.06)
    # and on a balanced resample: 0.742 and 0.975. Trained with graded positives (docs/training_log.md,
    # "Graded positives"), it ranks the positives by their quality and gives up a little AP on the 0/1 labels: the
    # default before it scored 0.758 and 0.977
    assert meta["metrics"]["val_ap"] > 0.735 and meta["metrics"]["val_balanced_ap"] > 0.97


# the default before graded positives, trained on the 0/1 labels with the torque test
# (docs/training_log.md: "The torque test")
BEFORE_GRADED_CHECKPOINT = DEFAULT_CHECKPOINT.with_name("cpn_before_graded.pt")


def test_checkpoint_before_graded_positives_matches_default_profile_and_learnt():
    model, meta = load_model(BEFORE_GRADED_CHECKPOINT)
    assert meta["model_config"] == load_config().model
    assert meta["metrics"]["val_ap"] > 0.75 and meta["metrics"]["val_balanced_ap"] > 0.97
    # under the 8 turns and mirrors: the pairs across 0.96-0.99, the pair 8 mm up 0.94-0.97
    s = _cube_scores(BEFORE_GRADED_CHECKPOINT, symmetries=True)
    assert max(s["diagonal"]) < 0.1 and max(s["top_to_side"]) < 0.1 and max(s["across_x_low"]) < 0.1
    assert min(s["across_x"]) > 0.9 and min(s["across_y_high"]) > 0.9 and min(s["across_x_8mm"]) > 0.85


# the default before the torque test in the labels (docs/training_log.md: "Pair normals and the hand fit together")
BEFORE_TORQUE_CHECKPOINT = DEFAULT_CHECKPOINT.with_name("cpn_before_torque.pt")


def test_checkpoint_before_the_torque_test_matches_default_profile():
    model, meta = load_model(BEFORE_TORQUE_CHECKPOINT)
    assert meta["model_config"] == load_config().model
    assert meta["metrics"]["val_ap"] > 0.75 and meta["metrics"]["val_balanced_ap"] > 0.97
    s = _cube_scores(BEFORE_TORQUE_CHECKPOINT)
    assert s["across_x"] > 0.9 and s["top_to_side"] < 0.1 and s["across_x_low"] < 0.1


# the model with the hand-fit input and without the pair normals (docs/training_log.md: "Hand fit, measured")
HAND_FIT_CHECKPOINT = DEFAULT_CHECKPOINT.with_name("cpn_hand_fit.pt")


def test_hand_fit_checkpoint_reads_the_hand_fit_and_learnt():
    model, meta = load_model(HAND_FIT_CHECKPOINT)
    assert meta["model_config"] == dataclasses.replace(load_config().model, pair_normals=False)
    # its validation scenes carry the labels from before the depth rule, where the default of that time
    # (git 45bcba6) scored 0.724
    assert meta["metrics"]["val_ap"] > 0.75


# the default profile fine-tuned on scenes with the current labels (docs/training_log.md: "Retrained on the current
# labels"): not the default yet, since it scores the analytic cube's pair across y only 0.58 (0.69
# averaged over the grid's 8 symmetries, under which the network is not exactly invariant)
CURRENT_LABELS_CHECKPOINT = DEFAULT_CHECKPOINT.with_name("cpn_current_labels.pt")


def test_current_labels_checkpoint_matches_default_profile_and_learnt_the_grasp_depth():
    model, meta = load_model(CURRENT_LABELS_CHECKPOINT)
    assert meta["model_config"] == dataclasses.replace(load_config().model, pair_normals=False, hand_fit=0)
    # its validation scenes carry the depth rule and the table rule (6.6 % positive)
    assert meta["metrics"]["val_ap"] > 0.72 and meta["metrics"]["val_balanced_ap"] > 0.96
    s = _cube_scores(CURRENT_LABELS_CHECKPOINT)
    assert s["across_x"] > 0.8 and s["top_to_side"] < 0.2 and s["across_x_low"] < 0.2
    # contacts 8 mm up, which the grasp depth lets the hand take (it moves back), are no longer table
    # collisions to it (0.59); the default of git 45bcba6, trained before the depth rule, scored them 0.14
    assert s["across_x_8mm"] > 0.4


# the default profile with the clear shares at 3, 4.5 and 6.5 mm, fine-tuned from the default on the joined-part
# labels, two epochs on half the training scenes, two on all of them, then three on 799 new scenes
# (docs/training_log.md: "Hand clearance", "Hand clearance, on all the data" and "Hand clearance, new scenes"):
# not the default, as the clutter table was not made with it
CLEAR_CHECKPOINT = DEFAULT_CHECKPOINT.with_name("cpn_clear.pt")


def test_clear_checkpoint_reads_the_clear_shares_and_learnt():
    model, meta = load_model(CLEAR_CHECKPOINT)
    assert meta["model_config"] == dataclasses.replace(load_config().model, hand_fit_clearances=(0.003, 0.0045, 0.0065))
    assert model.mlp[0].fc.weight.shape[1] == 2 * model.cfg.feature_dim + 3 + 3 + 3
    # its validation scenes (80 of the 799 new scenes) gave 0.785, 0.782 and 0.789 after the three epochs on them;
    # the model it was fine-tuned from gave 0.762 and 0.770 on its own (120 of the 1198 joined-part scenes), and on
    # half of those the default fine-tuned without the shares scored 0.702-0.714 over three epochs
    # (docs/training_log.md: "Touching parts, three epochs")
    assert meta["metrics"]["val_ap"] > 0.78 and meta["metrics"]["val_balanced_ap"] > 0.975
    # the weights of the clear shares were learnt (they start at zero)
    assert model.mlp[0].fc.weight[:, -3:].abs().max() > 0.05


def _cube_scores(checkpoint, symmetries: bool = False) -> dict:
    """The checkpoint's scores of named pairs on an analytic 4 cm cube resting on the table, seen from the top;
    with ``symmetries``, (8,) scores per pair: the cube under each of the grid's turns and mirrors."""
    model, _ = load_model(checkpoint)
    vol = cube_on_table(0.04, view="top")
    c = np.array([0.192, 0.192, 0.02])  # the cube's centre
    pairs = {
        "across_x": (c + [-0.02, 0, 0], c + [0.02, 0, 0]),
        "across_y_high": (c + [0, -0.02, 0.01], c + [0, 0.02, 0.01]),
        "diagonal": (c + [-0.02, -0.01, 0], c + [0.02, 0.012, 0.015]),  # not antipodal
        "top_to_side": (c + [0, 0, 0.02], c + [0.02, 0, -0.01]),  # normals 90 deg apart
        "across_x_low": (c + [-0.02, 0, -0.017], c + [0.02, 0, -0.017]),  # fingertips would hit the table
        "across_x_8mm": (c + [-0.02, 0, -0.012], c + [0.02, 0, -0.012]),  # graspable with the grasp depth
    }
    u = torch.from_numpy(np.stack([vol.grid.world_to_voxel(np.array(p)) for p in pairs.values()]).astype(np.float32))
    tsdf = torch.as_tensor(np.asarray(vol.tsdf), dtype=torch.float32)
    fit = HandFit.of_model(model.cfg, load_config())(tsdf, vol.grid, u)[None] if model.cfg.hand_fit else None
    if symmetries:
        return dict(zip(pairs, symmetric_scores(model, tsdf, u, None if fit is None else fit[0], count=8,
                                                each=True).T.tolist()))
    with torch.no_grad():
        return dict(zip(pairs, torch.sigmoid(model(tsdf[None, None], u[None], fit))[0].tolist()))


@pytest.mark.parametrize("checkpoint", [DEFAULT_CHECKPOINT, HAND_FIT_CHECKPOINT, CLEAR_CHECKPOINT],
                         ids=["default", "hand_fit", "clear"])
def test_shipped_checkpoint_scores_a_cube_sensibly(checkpoint):
    """Trained on fused scenes of procedural objects and primitives; an analytic 4 cm cube is new to it."""
    s = _cube_scores(checkpoint)
    assert s["across_x"] > 0.8 and s["across_y_high"] > 0.8
    assert s["diagonal"] < 0.5
    assert s["top_to_side"] < 0.2 and s["across_x_low"] < 0.2


def test_default_checkpoint_learnt_the_cone_and_the_grasp_depth_in_every_orientation():
    """Trained with hard mismatched negatives, the pair normals, the hand fit and the torque test
    (docs/training_log.md, "Hard mismatched negatives", "Pair normals and the hand fit together", "The torque
    test"): under the 8 turns and mirrors the pair 34 deg off the normals scored at most 0.015 and the low pair at most 0.007
    (the default before the hard negatives: up to 0.72). Trained with graded positives, whose targets are
    the pairs' clean-TSDF quality, it scores the pairs across 0.95-0.98 (the one higher up 0.87-0.95) and the
    pair 8 mm up 0.84-0.93 (the default before it: 0.96-0.99 and 0.94-0.97; before the torque test 0.76-0.85,
    before the hand fit 0.87, before the pair normals 0.70-0.71)."""
    s = _cube_scores(DEFAULT_CHECKPOINT, symmetries=True)
    assert max(s["diagonal"]) < 0.1 and max(s["top_to_side"]) < 0.1 and max(s["across_x_low"]) < 0.1
    assert min(s["across_x"]) > 0.9 and min(s["across_y_high"]) > 0.85
    assert min(s["across_x_8mm"]) > 0.8
