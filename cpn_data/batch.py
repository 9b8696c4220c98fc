"""Resumable, shardable batch runner used by every long command.

An item is (index, name); ``index`` is its position in the full, unsharded
list, so item k always gets ``numpy.random.default_rng([seed, k])`` whichever
shard or worker runs it. A shard ``I/N`` takes the items with index % N == I.
An item whose output file exists is skipped (outputs are renamed into place
only when complete). A failing item is recorded with its reason and the batch
goes on. ``summary.json`` in the output folder is merged under a file lock, so
shards running at once on a shared disk each add their records.
"""
from __future__ import annotations

import fcntl
import json
import multiprocessing as mp
import os
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from tqdm import tqdm

from cpn_data.errors import CpnError, InputError


@dataclass(frozen=True)
class Item:
    index: int  # position in the full list (seeds the item's generator)
    name: str  # output stem
    source: str = ""  # what the item is made from (for the summary)


def parse_shard(text: str | None) -> tuple[int, int]:
    """'I/N' -> (I, N) with 0 <= I < N; None -> (0, 1)."""
    if text is None:
        return 0, 1
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise InputError(f"--shard must look like I/N (e.g. 0/4), got '{text}'") from None
    if n < 1 or not 0 <= i < n:
        raise InputError(f"--shard {text}: need 0 <= I < N")
    return i, n


def shard_items(items: Sequence[Item], shard: tuple[int, int]) -> list[Item]:
    i, n = shard
    return [it for it in items if it.index % n == i]


def _run_one(args):
    fn, item = args
    start = time.perf_counter()
    try:
        record = fn(item) or {}
        record.setdefault("status", "ok")
    except CpnError as exc:
        record = {"status": "failed", "reason": str(exc)}
    except Exception as exc:  # a bug or an unexpected input: record it, keep the batch going
        last = traceback.extract_tb(exc.__traceback__)[-1]
        record = {"status": "failed",
                  "reason": f"{type(exc).__name__}: {exc} (at {Path(last.filename).name}:{last.lineno})"}
    record["name"] = item.name
    record["source"] = item.source
    record["seconds"] = round(time.perf_counter() - start, 3)
    return record


def _init_worker():
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass


def stale_items(items: Sequence[Item], out_dir: Path, suffix: str, differs: Callable[[Path], list[str]],
                overwrite: bool = False) -> set[str]:
    """Names of the finished items that were made with other settings, or cannot be read, to be redone.

    differs(path) gives the differing settings of a finished output (empty:
    same settings), or raises InputError for a file it cannot read (cut
    short, damaged, not of its kind). Without ``overwrite`` any such item is
    an InputError naming the file and the keys (or why it cannot be read), so
    a run never mixes items of two settings.
    """
    stale, unreadable = {}, {}
    for it in items:
        path = Path(out_dir) / f"{it.name}{suffix}"
        if path.exists():
            try:
                keys = differs(path)
            except InputError as exc:
                unreadable[it.name] = exc
                continue
            if keys:
                stale[it.name] = (path, keys)
    if (stale or unreadable) and not overwrite:
        what = []
        if unreadable:
            what.append(f"{next(iter(unreadable.values()))} ({len(unreadable)} finished item(s) cannot be read)")
        if stale:
            path, keys = next(iter(stale.values()))
            what.append(f"{path}: made with other settings: {'; '.join(keys)} ({len(stale)} finished item(s) "
                        f"differ)")
        raise InputError(f"{'; and '.join(what)}; pass --overwrite to redo them"
                         + ("" if unreadable else ", or keep their settings or pick another --out"))
    return set(stale) | set(unreadable)


def run_batch(items: Sequence[Item], fn: Callable[[Item], dict], out_dir: Path, suffix: str,
              workers: int = 1, desc: str = "items", redo: set[str] = frozenset()) -> list[dict]:
    """Run ``fn`` on every item whose ``out_dir/<name><suffix>`` does not exist yet (or is in ``redo``).

    fn must be picklable (a module-level function or functools.partial) and
    write its own output atomically. Returns this run's records (finished,
    skipped and failed items) and merges them into ``out_dir/summary.json``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    todo, records = [], []
    for it in items:
        if (out_dir / f"{it.name}{suffix}").exists() and it.name not in redo:
            records.append({"name": it.name, "source": it.source, "status": "skipped",
                            "reason": "already done"})
        else:
            todo.append(it)
    bar = tqdm(total=len(todo), desc=desc, unit="item", dynamic_ncols=True)
    try:
        if workers <= 1 or len(todo) <= 1:
            for it in todo:
                records.append(_run_one((fn, it)))
                _update_bar(bar, records[-1])
        else:
            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_init_worker, maxtasksperchild=50) as pool:
                for record in pool.imap_unordered(_run_one, [(fn, it) for it in todo]):
                    records.append(record)
                    _update_bar(bar, record)
    finally:
        bar.close()
        merge_summary(out_dir / "summary.json", records)
    return records


def _update_bar(bar, record: dict) -> None:
    bar.update(1)
    if record["status"] == "failed":
        tqdm.write(f"  {record['name']}: {record['reason']}", file=sys.stderr)


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary name, renamed when complete."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def read_summary(path: Path) -> dict:
    """summary.json as a dict; a damaged file is kept as summary.json.bad and a fresh one started."""
    path = Path(path)
    if not path.exists():
        return {"items": {}}
    try:
        summary = json.loads(path.read_text())
        if isinstance(summary, dict):
            return summary
    except (json.JSONDecodeError, UnicodeDecodeError):
        pass
    bad = path.with_name(path.name + ".bad")
    os.replace(path, bad)
    tqdm.write(f"warning: {path} was damaged; kept as {bad.name}, starting a new summary", file=sys.stderr)
    return {"items": {}}


def merge_summary(path: Path, records: list[dict]) -> dict:
    """Merge records into summary.json (by name, newest wins; 'skipped' keeps the old record)."""
    path = Path(path)
    lock = path.with_name(path.name + ".lock")
    with open(lock, "w") as lf:
        fcntl.flock(lf, fcntl.LOCK_EX)
        summary = read_summary(path)
        items = summary.setdefault("items", {})
        for r in records:
            if r["status"] == "skipped" and r["name"] in items:
                continue
            items[r["name"]] = r
        states = [r["status"] for r in items.values()]
        summary["counts"] = {s: states.count(s) for s in ("ok", "failed", "skipped")}
        summary["failed"] = {n: r["reason"] for n, r in items.items() if r["status"] == "failed"}
        write_text_atomic(path, json.dumps(summary, indent=1, sort_keys=True))
    return summary
