"""``cpn eval-clutter``: clutter removal in simulation, round by round.

A round places N objects (``eval.num_objects``, cycled over rounds) by the
protocol of :mod:`cpn_eval.clutter_scene`, then attempts grasps until the
workspace is clear, ``eval.max_failures`` attempts in a row fail, or the
detector returns no grasp (at most ``eval.max_attempts_factor`` x N
attempts). Each attempt observes the scene, detects, executes the best grasp:

- ``--robot hand`` (VGN): six clean views (:func:`clutter_scene.hand_views`)
  fused into a TSDF, the floating hand executes (:func:`grasping.execute_hand`);
- ``--robot arm``: the closed loop of :mod:`cpn_eval.closed_loop` (wrist
  camera, re-planning on the way down); ``--open-loop`` fuses the make-scenes
  views (``scene.views`` on the spherical cap) first, plans once, and moves
  the arm there. Either way the arm takes the best grasp it can reach clear of
  the table and tray (:mod:`cpn_eval.reach`).

Round k uses ``numpy.random.default_rng([seed, k])`` and is written to
``OUT/rounds/round_<k>.json`` when complete, so a run resumes at the next
unfinished round and shards / workers give the same rounds. ``--single``
puts each object alone, ``eval.single_trials`` times (``OUT/objects/``).
``OUT/results.json`` pools every finished record (DESIGN.md section 4).
Every record names the environment it was made in
(:func:`cpn_data.environment.fingerprint`): rounds repeat exactly only
within one (same packages, same machine).
"""
from __future__ import annotations

import collections
import dataclasses
import functools
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cpn_data import camera, environment, noise
from cpn_data.batch import Item, run_batch, shard_items, write_text_atomic
from cpn_data.config import Config, fill_added, settings_diff
from cpn_data.errors import InputError
from cpn_data.geometry import make_transform
from cpn_data.grid import Grid
from cpn_data.objects import resolve_objects
from cpn_data.tsdf import TSDFVolume
from cpn_eval import clutter_scene, eval_metrics
from cpn_eval.contacts import observed_faces
from cpn_eval.detector import GraspDetector
from cpn_eval.grasping import ArmMotion, Outcome, execute_hand, grasp_with_arm
from cpn_eval.reach import first_reachable
from cpn_eval.scorers import make_scorer
from cpn_eval.volume import Volume

ROUND_SUFFIX = ".json"
PNG_ROUNDS = 2  # rounds (and single-object items) whose first eval.png_attempts attempts get a PNG


@dataclass(frozen=True)
class EvalJob:
    """Everything a worker needs (picklable)."""

    cfg: Config
    specs: tuple  # ObjectSpec, the object set in a fixed order
    out: str
    scorer: str = "antipodal"
    checkpoint: str | None = None
    device: str = "cpu"
    noise: bool = False
    open_loop: bool = False
    seed: int = 0


# ---------------------------------------------------------------------- detection


@functools.lru_cache(maxsize=4)
def _detector(cfg, scorer: str, checkpoint: str | None, device: str, seed: int) -> GraspDetector:
    return GraspDetector(make_scorer(scorer, checkpoint, device, seed, cfg), cfg, device)


def detector_for(job: EvalJob, index: int) -> GraspDetector:
    """The job's detector (one per process); the random scorer is seeded per round."""
    seed = int(np.random.default_rng([job.seed, index]).integers(2 ** 31)) if job.scorer == "random" else 0
    return _detector(job.cfg, job.scorer, job.checkpoint, job.device, seed)


def detect(detector: GraspDetector, volume: Volume, world):
    """Grasps on ``volume``, with the world's tray walls as known obstacles."""
    return detector.detect(volume, obstacles=clutter_scene.obstacles(world))


def fuse_views(cfg, world, K, extrinsics, size, add_noise: bool, rng) -> TSDFVolume:
    """Render ``extrinsics`` (V, 4, 4) T_cam_world views (size = (W, H) px), optionally noisy, into a new TSDF."""
    fusion = TSDFVolume.from_config(cfg.tsdf)
    width, height = size
    for T in extrinsics:
        _, depth, _ = camera.render(world.client, K, T, width, height, cfg.scene.near, cfg.scene.far)
        if add_noise:
            depth = noise.kinect_noise(depth, K, rng)
        fusion.integrate(depth, K, T)
    return fusion


# ---------------------------------------------------------------------- one attempt


def _grasp_record(grasp) -> dict | None:
    """The grasps-JSON entry of the executed grasp, with its pair's normal quality (``quality``) beside."""
    if grasp is None:
        return None
    record = grasp.to_dict()
    if grasp.quality is not None:
        record["quality"] = round(float(grasp.quality), 4)
    return record


def object_poses(world) -> list[dict]:
    """The objects as an attempt finds them: ``[{"name", "scale", "pose"}, ...]``, one per dynamic body.

    pose: T_world_object (4 x 4 nested lists, metres); scale: the body's mesh
    against the object's own, so world = pose @ (scale * the object's vertices),
    as a scene file's ``objects/scales`` (DESIGN.md section 4). With them an
    attempt's grasp can be labelled afterwards on the true geometry.
    """
    return [{"name": b.name, "scale": round(float(b.scale), 6), "pose": np.round(b.pose(), 6).tolist()}
            for b in world.bodies]


def _attempt_hand(job: EvalJob, world, detector, rng) -> tuple:
    cfg = job.cfg
    t = time.perf_counter()
    K, views, size = clutter_scene.hand_views(cfg)
    fusion = fuse_views(cfg, world, K, views, size, job.noise, rng)
    observe = 1e3 * (time.perf_counter() - t)
    result = detect(detector, Volume.from_tsdf(fusion), world)
    timing = {"observe": observe, "detect": result.timings_ms["total"]}
    if not result.grasps:
        return None, None, result, timing
    outcome = execute_hand(world, result.grasps[0], cfg)
    return result.grasps[0], outcome, result, timing


def _attempt_arm_open_loop(job: EvalJob, world, arm, home, detector, rng) -> tuple:
    cfg = job.cfg
    t = time.perf_counter()
    centre = clutter_scene.grid_centre(cfg)
    sc = cfg.scene
    K = camera.intrinsics_from_fov(sc.width, sc.height, sc.fov_y)
    views = camera.sample_views(rng, centre, sc.radius, sc.polar, sc.views)
    fusion = fuse_views(cfg, world, K, views, (sc.width, sc.height), job.noise, rng)
    observe = 1e3 * (time.perf_counter() - t)
    result = detect(detector, Volume.from_tsdf(fusion), world)
    arm.set_q(home)
    t = time.perf_counter()
    index, taken, unreachable = first_reachable(arm, world, result.grasps, cfg.eval)
    timing = {"observe": observe, "detect": result.timings_ms["total"], "reach": 1e3 * (time.perf_counter() - t),
              "unreachable": len(unreachable)}
    if index is None:
        return None, None, result, timing
    outcome = grasp_with_arm(ArmMotion(world, arm, cfg), taken, cfg)
    return taken, outcome, result, timing


def arm_base(cfg) -> np.ndarray:
    """T_world_base of the arm: ``eval.arm_reach`` from the tray centre along -x, on the table top."""
    c = clutter_scene.grid_centre(cfg)
    return make_transform(np.eye(3), [c[0] - cfg.eval.arm_reach, c[1], 0.0])


def home_pose(cfg) -> np.ndarray:
    """T_world_tcp at the start of an attempt: over the tray centre, ``eval.home_height`` up, looking down."""
    c = clutter_scene.grid_centre(cfg)
    return make_transform(np.diag([1.0, -1.0, -1.0]), [c[0], c[1], cfg.eval.home_height])


def add_arm(world, cfg):
    """The Panda arm at its base, joints at the home pose; returns (arm, home joints)."""
    from cpn_eval.panda import PandaArm

    arm = PandaArm(world, arm_base(cfg), cfg.eval)
    if not arm.solve_ik(home_pose(cfg)):
        raise InputError(f"eval.home_height = {cfg.eval.home_height}: the home pose is out of the arm's reach")
    arm.fingers.set_opening(cfg.eval.max_width)
    return arm, arm.q()


# ---------------------------------------------------------------------- rounds


def _png(job: EvalJob, name: str, result, grasp, outcome: Outcome | None) -> str:
    from cpn_eval.grasp_plot import plot_grasps

    path = Path(job.out) / "png" / f"{name}.png"
    title = f"{name}: {outcome.reason if outcome else 'no grasp'} ({job.scorer})"
    shown = [grasp] + [g for g in result.grasps if g is not grasp] if grasp is not None else []
    faces = observed_faces(result.contacts, Grid.from_config(job.cfg.tsdf))  # not the edges of the views
    plot_grasps(path, result.contacts.vertices, faces, shown, job.cfg.gripper.width_margin,
                title=title)
    return str(path)


def _scene_png(job: EvalJob, world, name: str) -> None:
    import cv2

    sc = job.cfg.scene
    K = camera.intrinsics_from_fov(sc.width, sc.height, sc.fov_y)
    c = clutter_scene.grid_centre(job.cfg)
    T = camera.look_at(c + np.array([0.35, -0.35, 0.45]), c)
    rgb, _, _ = camera.render(world.client, K, T, sc.width, sc.height, sc.near, sc.far)
    path = Path(job.out) / "png" / f"{name}_scene.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), rgb[..., ::-1])


def run_attempts(job: EvalJob, world, index: int, rng, max_attempts: int, name: str,
                 png: bool) -> tuple[list, str]:
    """Attempts on ``world`` until it is clear, max_failures in a row, no grasp, or ``max_attempts``.

    index: the item (seeds the random scorer); png: draw the first ``eval.png_attempts``
    attempts. Returns (attempt records, end reason).
    """
    cfg, e = job.cfg, job.cfg.eval
    detector = detector_for(job, index)
    arm = home = None
    if e.robot == "arm":
        arm, home = add_arm(world, cfg)
    attempts, failures, end = [], 0, "max_attempts"
    while len(attempts) < max_attempts:
        if not world.bodies:
            end = "cleared"
            break
        if failures >= e.max_failures:
            end = "two_failures" if e.max_failures == 2 else f"{e.max_failures}_failures"
            break
        t0 = time.perf_counter()
        before = object_poses(world)
        if e.robot == "hand":
            grasp, outcome, result, timing = _attempt_hand(job, world, detector, rng)
        elif job.open_loop:
            grasp, outcome, result, timing = _attempt_arm_open_loop(job, world, arm, home, detector, rng)
        else:
            from cpn_eval.closed_loop import closed_loop_attempt

            arm.set_q(home)
            arm.fingers.set_opening(e.max_width)
            grasp, outcome, result, timing = closed_loop_attempt(job, world, arm, detector, rng)
        if grasp is None and (outcome is None or outcome.reason == "no_grasp"):
            end = "no_grasp"
            if png and len(attempts) < e.png_attempts and result is not None:
                _png(job, f"{name}_attempt_{len(attempts)}_no_grasp", result, None, None)
            break
        timing.update(outcome.timing_ms)
        gone = clutter_scene.remove_outside(world, cfg)
        clutter_scene.wait_to_rest(world, 1.0)
        gone += clutter_scene.remove_outside(world, cfg)
        timing["total"] = 1e3 * (time.perf_counter() - t0)
        record = {"grasp": _grasp_record(grasp), "success": bool(outcome.success), "reason": outcome.reason,
                  "held": outcome.held, "opening": round(outcome.opening, 4), "detail": outcome.detail, "fell_out": gone,
                  "objects_left": len(world.bodies), "objects_before": before,
                  "timing_ms": {k: round(v, 1) for k, v in timing.items()}}
        if png and len(attempts) < e.png_attempts:
            record["png"] = _png(job, f"{name}_attempt_{len(attempts)}", result, grasp, outcome)
        attempts.append(record)
        failures = 0 if outcome.success else failures + 1
    return attempts, end


def run_round(job: EvalJob, index: int) -> dict:
    """Round ``index``: its record (DESIGN.md section 4)."""
    cfg, e = job.cfg, job.cfg.eval
    rng = np.random.default_rng([job.seed, index])
    n = e.num_objects[index % len(e.num_objects)]
    specs = [job.specs[i] for i in rng.integers(0, len(job.specs), size=n)]
    start = time.perf_counter()
    world, info = clutter_scene.build_world(cfg, specs, Path(job.out) / "collision", rng)
    name = f"round_{index:06d}"
    try:
        if index < PNG_ROUNDS:
            _scene_png(job, world, name)
        placed = len(world.bodies)
        attempts, end = run_attempts(job, world, index, rng, e.max_attempts_factor * max(placed, 1), name,
                                     png=index < PNG_ROUNDS)
        left = [b.name for b in world.bodies]
    finally:
        world.close()
    removed = sum(a["success"] for a in attempts)
    return {"index": index, "num_objects": n, "objects": placed, "removed": removed, "end": end,
            "objects_drawn": [s.name for s in specs], "left_out": info["removed"], "left": left,
            "attempts": attempts, "seconds": round(time.perf_counter() - start, 2),
            "environment": environment.fingerprint()}


def run_single(job: EvalJob, index: int) -> dict:
    """Object ``index`` alone in the workspace, ``eval.single_trials`` times (the paper's EGAD study)."""
    cfg, e = job.cfg, job.cfg.eval
    spec = job.specs[index]
    trials = []
    start = time.perf_counter()
    for trial in range(e.single_trials):
        rng = np.random.default_rng([job.seed, index, trial])
        world, _ = clutter_scene.build_world(cfg, [spec], Path(job.out) / "collision", rng)
        try:
            if not world.bodies:
                trials.append({"success": False, "reason": "left_workspace", "grasp": None})
                continue
            attempts, end = run_attempts(job, world, index, rng, 1, f"{spec.name}_trial_{trial}",
                                         png=index < PNG_ROUNDS and trial == 0)
        finally:
            world.close()
        trials.append(attempts[0] if attempts else {"success": False, "reason": end, "grasp": None})
    successes = sum(t["success"] for t in trials)
    return {"index": index, "object": spec.name, "trials": trials, "successes": successes,
            "success_rate": round(successes / len(trials), 4), "seconds": round(time.perf_counter() - start, 2),
            "environment": environment.fingerprint()}


def _write_record(item: Item, job: EvalJob, folder: str, fn) -> dict:
    record = fn(job, item.index)
    write_text_atomic(Path(job.out) / folder / f"{item.name}{ROUND_SUFFIX}", json.dumps(record, indent=1))
    keys = ("objects", "removed", "end", "successes", "success_rate")
    return {k: record[k] for k in keys if k in record} | {"attempts": len(record.get("attempts", record.get("trials", [])))}


# may change between runs into one OUT: the round count, the PNGs, and the training settings (a checkpoint
# carries its own network; [train] never reaches an evaluation)
SETTINGS_FREE = ("config.eval.rounds", "config.eval.png_attempts", "config.train")


def _check_settings(out: Path, folder: str, settings: dict, overwrite: bool) -> None:
    """InputError when ``out`` holds records of other settings (or, with ``overwrite``, delete them)."""
    path = out / "config.json"
    records = out / folder
    if not path.is_file() or not any(records.glob(f"*{ROUND_SUFFIX}")):
        return
    try:
        stored = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        stored = None
    if not isinstance(stored, dict):
        if not overwrite:
            raise InputError(f"{path}: unreadable (not the JSON object eval-clutter writes), so the records in "
                             f"{records} cannot be checked; pass --overwrite to redo them, or pick another --out")
        stored = {}
    if isinstance(stored.get("config"), dict):  # an OUT from before a setting existed did what its off value does
        stored["config"] = fill_added(stored["config"])
    keys = settings_diff(stored, settings, ignore=SETTINGS_FREE)
    if not keys:
        return
    if not overwrite:
        raise InputError(f"{path}: {out} holds records made with other settings: {'; '.join(keys[:5])}"
                         f"{' ...' if len(keys) > 5 else ''}; pass --overwrite to redo them, or pick another --out")
    for f in records.glob(f"*{ROUND_SUFFIX}"):
        f.unlink()


def read_records(folder: Path) -> list[dict]:
    """Every finished record in ``folder`` (round_*.json or object files), by index."""
    records = []
    for path in sorted(Path(folder).glob(f"*{ROUND_SUFFIX}")):
        if path.name in ("summary.json", "config.json"):
            continue
        try:
            record = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"{path}: damaged record ({exc}); delete it to run that round again") from None
        if not isinstance(record, dict) or not isinstance(record.get("index"), int):
            raise InputError(f"{path}: not a record of eval-clutter (no index); delete it to run that round again")
        records.append(record)
    return sorted(records, key=lambda r: r["index"])


# ---------------------------------------------------------------------- the command


def evaluate(cfg, objects: str, out, scorer: str = "antipodal", checkpoint=None, device: str = "cpu",
             noise_on: bool | None = None, single: bool = False, open_loop: bool = False, workers: int = 1,
             shard: tuple[int, int] = (0, 1), seed: int = 0, overwrite: bool = False) -> dict:
    """Run (or resume) an evaluation into ``out``; returns results.json's content.

    cfg: the full config (``cfg.eval`` the protocol); objects: a set name or
    folder; scorer: cpn | antipodal | random (cpn needs ``checkpoint``);
    noise_on: Kinect noise (None: ``eval.arm_noise`` or ``eval.hand_noise``).
    An ``out`` that holds records made with other settings is refused (naming
    the keys) unless ``overwrite``, which deletes them; more rounds are fine.
    """
    e = cfg.eval
    specs = resolve_objects(cfg, objects)
    if not specs:
        raise InputError(f"--objects {objects}: no objects")
    if open_loop and e.robot != "arm":
        raise InputError("--open-loop is a way of running the arm (plan once from the make-scenes views): "
                         "it needs --robot arm")
    # an unknown scorer or a missing or broken checkpoint is one error now, not a failed record per round
    make_scorer(scorer, checkpoint, "cpu", seed, cfg)
    if noise_on is None:
        noise_on = e.arm_noise if e.robot == "arm" else e.hand_noise
    if e.max_width < cfg.detect.ray_max:
        cfg = dataclasses.replace(cfg, detect=dataclasses.replace(cfg.detect, ray_max=e.max_width))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    job = EvalJob(cfg, tuple(specs), str(out), scorer, None if checkpoint is None else str(checkpoint), device,
                  bool(noise_on), bool(open_loop), int(seed))
    settings = {"config": cfg.to_dict(), "objects": objects, "scorer": scorer, "checkpoint": job.checkpoint,
                "noise": job.noise, "single": single, "open_loop": open_loop, "seed": seed}
    folder = "objects" if single else "rounds"
    _check_settings(out, folder, settings, overwrite)
    write_text_atomic(out / "config.json", json.dumps(settings, indent=1, sort_keys=True))
    if single:
        items = [Item(k, s.name, s.source) for k, s in enumerate(specs)]
        fn = functools.partial(_write_record, job=job, folder=folder, fn=run_single)
    else:
        items = [Item(k, f"round_{k:06d}", f"{e.mode}:{e.num_objects[k % len(e.num_objects)]}")
                 for k in range(e.rounds)]
        fn = functools.partial(_write_record, job=job, folder=folder, fn=run_round)
    start = time.perf_counter()
    batch = run_batch(shard_items(items, shard), fn, out / folder, ROUND_SUFFIX, workers=workers,
                      desc="eval-clutter")
    elapsed = time.perf_counter() - start
    records = read_records(out / folder)
    if single:
        trials = [t for r in records for t in r["trials"]]
        rounds = [{"num_objects": 1, "objects": 1, "removed": int(t["success"]), "end": t["reason"],
                   "attempts": [t] if t.get("grasp") else []} for t in trials]
        summary = eval_metrics.summarize(rounds)
        summary["trials"] = len(trials)
        extra = {"by_object": {r["object"]: r["success_rate"] for r in records}}
    else:
        summary = eval_metrics.summarize(records)
        extra = {"by_count": eval_metrics.by_count(records)}
    done = [b for b in batch if b["status"] == "ok"]
    attempts = sum(b.get("attempts", 0) for b in done)
    summary["seconds"] = round(elapsed, 1)
    summary["seconds_per_attempt"] = round(elapsed * workers / attempts, 2) if attempts else None
    summary["failed_items"] = {b["name"]: b["reason"] for b in batch if b["status"] == "failed"}
    # where the records were made: fingerprint -> records ("unknown" for records from before fingerprints)
    made_in = dict(collections.Counter(r.get("environment", "unknown") for r in records))
    results = {"summary": summary, **extra, "rounds": records, "config": settings,
               "environment": environment.describe() | {"fingerprint": environment.fingerprint()},
               "environments": made_in}
    write_text_atomic(out / "results.json", json.dumps(results, indent=1))
    return results
