"""Run folders: one folder per job, everything a stage needs from the previous one.

::

    runs/20261213-193512/
      config.yaml        the config used (all sections, every key), reloaded by --resume
      run.json           stage status (done / interrupted / fault), the last fault, the state
      log.jsonl          structured log: one JSON object per line (transitions, progress, log lines)
      scan/              the dataset (transforms.json + images/), written incrementally
      field/             the field checkpoint and its training report
      proposals.json     where the objects are (the propose stage's output)
      poses.json         the fitted poses (DESIGN.md), with "error" where the truth is known
      overlays/          model silhouettes over captured views
      report.md          the numbers and the images

Every file except the log is written atomically (:mod:`fitngp.io`); the log is appended one
line at a time and flushed, so a crash loses at most a partial last line, which the reader skips.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import socket
import threading
import time
from pathlib import Path
from typing import Any, TypeVar

import yaml

from fitngp.cell.machine import Stage
from fitngp.io import atomic_write_json, atomic_write_text

JOB_STAGES = (Stage.SCAN, Stage.FIELD, Stage.PROPOSE, Stage.FIT, Stage.RESCAN)
"""The stages a job runs, in order, each reading what the previous one wrote."""

RUN_FILE = "run.json"


def config_to_dict(config: Any) -> dict[str, Any]:
    """A Config as plain YAML-able data (tuples become lists; ``source`` is left out)."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    d = plain(config)
    d.pop("source", None)
    return d


def _read_meta(path: Path) -> dict[str, Any]:
    """``run.json``; a corrupt one is an InputError (exit 2) that says what to do, not a traceback."""
    from fitngp.errors import InputError

    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: corrupt run record ({e}); this run cannot be resumed: start a new run "
                         "(its scan/ is a dataset: fitngp field train / fitngp fit can still use it)") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("stages", {}), dict):
        raise InputError(f"{path}: corrupt run record (not a mapping with 'stages'); start a new run")
    return meta


class RunFolder:
    """One run's folder and its bookkeeping (``run.json``). Thread-safe."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self._lock = threading.Lock()
        self._log_lock = threading.Lock()
        self.meta: dict[str, Any] = {}
        if (self.root / RUN_FILE).is_file():
            self.meta = _read_meta(self.root / RUN_FILE)
        self.meta.setdefault("stages", {})

    # --- creating and opening ---------------------------------------------------------------

    @classmethod
    def create(cls, runs_dir: str | Path, config: Any, name: str | None = None) -> RunFolder:
        """A new ``runs_dir/<timestamp>/`` (a suffix keeps two runs in one second apart)."""
        runs_dir = Path(runs_dir)
        runs_dir.mkdir(parents=True, exist_ok=True)
        stamp = name or time.strftime("%Y%m%d-%H%M%S")
        root, i = runs_dir / stamp, 1
        while True:
            try:
                root.mkdir()
                break
            except FileExistsError:
                i += 1
                root = runs_dir / f"{stamp}-{i}"
        run = cls(root)
        run.write_config(config)
        run.meta.update({"created": time.time(), "cell": config.cell.name,
                         "config_source": config.source, "stages": {}})
        run.save()
        return run

    @classmethod
    def open(cls, root: str | Path) -> RunFolder:
        """An existing run folder; raises InputError if it is not one."""
        from fitngp.errors import InputError

        root = Path(root)
        if not (root / RUN_FILE).is_file():
            raise InputError(f"{root}: not a run folder (no {RUN_FILE}); pass a folder under runs/")
        return cls(root)

    def write_config(self, config: Any) -> None:
        text = "# the config this run used (fitngp run --resume reloads it)\n"
        text += yaml.safe_dump(config_to_dict(config), sort_keys=False)
        atomic_write_text(self.config_path, text)

    # --- paths ------------------------------------------------------------------------------

    @property
    def config_path(self) -> Path:
        return self.root / "config.yaml"

    @property
    def scan_dir(self) -> Path:
        return self.root / "scan"

    @property
    def field_dir(self) -> Path:
        return self.root / "field"

    @property
    def proposals_path(self) -> Path:
        return self.root / "proposals.json"

    @property
    def poses_path(self) -> Path:
        return self.root / "poses.json"

    @property
    def overlays_dir(self) -> Path:
        return self.root / "overlays"

    @property
    def report_path(self) -> Path:
        return self.root / "report.md"

    @property
    def log_path(self) -> Path:
        return self.root / "log.jsonl"

    # --- stage bookkeeping ------------------------------------------------------------------

    def save(self) -> None:
        with self._lock:
            atomic_write_json(self.root / RUN_FILE, self.meta)

    def stage_status(self, stage: Stage) -> str | None:
        return self.meta["stages"].get(stage.value, {}).get("status")

    def is_done(self, stage: Stage) -> bool:
        return self.stage_status(stage) == "done"

    def mark(self, stage: Stage, status: str, **info: Any) -> None:
        """Record a stage's status (``running``, ``done``, ``interrupted``, ``fault``)."""
        entry = dict(self.meta["stages"].get(stage.value, {}))
        entry.update(info, status=status, time=time.time())
        self.meta["stages"][stage.value] = entry
        self.save()

    def reset_from(self, stage: Stage) -> None:
        """Forget that ``stage`` and every later one finished (to rerun them on saved data)."""
        later = JOB_STAGES[JOB_STAGES.index(stage):] if stage in JOB_STAGES else ()
        for s in later:
            if s.value in self.meta["stages"]:
                self.meta["stages"][s.value]["status"] = "pending"
        self.save()

    def next_stage(self) -> Stage | None:
        """The first job stage not done yet (None: the run is complete)."""
        for s in JOB_STAGES:
            if not self.is_done(s):
                return s
        return None

    def set(self, **info: Any) -> None:
        self.meta.update(info)
        self.save()

    def remove_orphans(self) -> list[Path]:
        """Remove the temporary files of atomic writes (``.NAME.XXXX.tmp``) a killed job left in
        the run folder; returns them. The files they were to replace are intact (old or new)."""
        removed = []
        for p in sorted(self.root.rglob(".*.tmp")):
            if p.is_file() and not p.name.startswith(LOCK_FILE):
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
                    removed.append(p)
        return removed

    # --- the structured log -----------------------------------------------------------------

    def log(self, record: dict[str, Any]) -> None:
        line = json.dumps({"t": time.time(), **record}, default=str)
        with self._log_lock:
            with open(self.log_path, "a", encoding="utf-8") as f:
                f.write(line + "\n")
                f.flush()
                os.fsync(f.fileno())

    def read_log(self) -> list[dict[str, Any]]:
        out = []
        if self.log_path.is_file():
            for line in self.log_path.read_text(encoding="utf-8").splitlines():
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:  # a crash mid-line
                    continue
        return out

    def describe(self) -> str:
        """A few words for the operator: "run 20261213-193512 stopped in field" or "finished"."""
        nxt = self.next_stage()
        if nxt is None:
            return f"run {self.root.name} finished"
        status = self.stage_status(nxt)
        how = {"fault": "faulted", "interrupted": "stopped", "running": "stopped"}.get(status or "", "stopped")
        return f"run {self.root.name} {how} in {nxt.value}"

    def __repr__(self) -> str:
        return f"RunFolder({str(self.root)!r})"


def list_runs(runs_dir: str | Path) -> list[RunFolder]:
    """The run folders directly under ``runs_dir``, newest first (by creation time, then name)."""
    runs_dir = Path(runs_dir)
    if not runs_dir.is_dir():
        return []
    runs = []
    for d in runs_dir.iterdir():
        if d.is_dir() and (d / RUN_FILE).is_file():
            try:
                runs.append(RunFolder(d))
            except (OSError, ValueError):  # a half-written or foreign run.json: not a run to offer
                continue
    return sorted(runs, key=lambda r: (float(r.meta.get("created") or 0.0), r.root.name), reverse=True)


def latest_run(runs_dir: str | Path, *, finished: bool) -> RunFolder | None:
    """The newest run under ``runs_dir`` that is finished (every job stage done, poses written), or
    the newest unfinished one that got somewhere (a stage started) — the one to offer for resume.
    Only the newest run is looked at for the unfinished case: an older one was left behind on purpose."""
    for run in list_runs(runs_dir):
        done = run.next_stage() is None
        if finished and done and run.poses_path.is_file():
            return run
        if not finished:
            return None if done or not run.meta.get("stages") else run
    return None


LOCK_FILE = ".fitngp.lock"
"""In a runs folder while a job runs there: the owner's pid and host (JSON)."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


_Lock = TypeVar("_Lock", bound="JobLock")


class JobLock:
    """One job at a time on a resource: ``acquire`` creates the lock file (owner pid and host, JSON)
    atomically or raises InputError naming the job that holds it; a lock left by a process that
    is gone (on this host) is taken over (``took_over`` says whose it was). ``release`` removes it
    if it is still ours. Subclasses name the resource in the refusal."""

    def __init__(self, path: str | Path, **about: Any):
        self.path = Path(path)
        self.owner = {"pid": os.getpid(), "host": socket.gethostname()}
        self.about = about
        self.took_over: dict[str, Any] | None = None
        self.owned = False

    def _holder(self) -> dict[str, Any] | None:
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            return None
        except (OSError, ValueError):
            return {}
        return data if isinstance(data, dict) else {}

    def refusal(self, pid: int, where: str, holder: dict[str, Any]) -> str:
        return (f"{self.path.parent}: another job is running here (pid {pid}{where}, {self.path}); wait for it "
                "to end, or use another --out")

    def acquire(self: _Lock, reentrant: bool = False) -> _Lock:
        """Take the lock; ``reentrant``: a lock this process already holds is fine (and stays its
        first holder's to release)."""
        from fitngp.errors import InputError

        held = self._holder() or {}
        if reentrant and held.get("pid") == self.owner["pid"] and held.get("host") == self.owner["host"]:
            return self

        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f"{self.path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({**self.owner, **self.about, "since": time.time()}), encoding="utf-8")
        try:
            for _ in range(5):
                with contextlib.suppress(FileExistsError):
                    os.link(tmp, self.path)  # atomic: fails when the lock exists, never half-written
                    self.owned = True
                    return self
                holder = self._holder()
                if holder is None:
                    continue  # released in between: try again
                pid, host = holder.get("pid"), holder.get("host")
                if isinstance(pid, int) and pid == self.owner["pid"] and host == self.owner["host"]:
                    raise InputError(self.refusal(pid, " (this process)", holder))
                if isinstance(pid, int) and host and (host != self.owner["host"] or _alive(pid)):
                    raise InputError(self.refusal(pid, "" if host == self.owner["host"] else f" on {host}", holder))
                # a dead owner on this host (or an unreadable lock): take it over
                stale = self.path.with_name(f"{self.path.name}.stale.{os.getpid()}")
                with contextlib.suppress(FileNotFoundError):  # another process took it first
                    os.replace(self.path, stale)
                    stale.unlink()
                self.took_over = holder
            raise InputError(f"{self.path}: could not take the lock; remove it if no job runs")
        finally:
            tmp.unlink(missing_ok=True)

    def took_over_line(self) -> str | None:
        """The note for the operator when a stale lock was taken over (None when it was free)."""
        if self.took_over is None:
            return None
        return f"note: took over {self.path} left by pid {self.took_over.get('pid', '?')}, which is gone"

    def release(self) -> None:
        holder = self._holder() or {}
        if self.owned and holder.get("pid") == self.owner["pid"] and holder.get("host") == self.owner["host"]:
            self.path.unlink(missing_ok=True)
        self.owned = False


class RunsLock(JobLock):
    """One job at a time in a runs folder (``LOCK_FILE`` in it)."""

    def __init__(self, folder: str | Path):
        super().__init__(Path(folder) / LOCK_FILE)


class RunLock(JobLock):
    """One job at a time on a run folder (``LOCK_FILE`` inside it): a job that writes it, or a
    resume of it, holds this for as long as the run is the cell's."""

    def __init__(self, run_dir: str | Path):
        super().__init__(Path(run_dir) / LOCK_FILE)

    def refusal(self, pid: int, where: str, holder: dict[str, Any]) -> str:
        return (f"{self.path.parent}: this run is held by another job (pid {pid}{where}, {self.path}); wait for "
                "it to end before resuming it")


CELL_LOCK_DIR_ENV = "FITNGP_LOCK_DIR"
"""Where the cells' device locks live (default: ``fitngp-locks`` in the system's temp folder)."""


def cell_lock_key(config: Any) -> str:
    """Which cell a config drives: the arm's controller address, or the simulated cell's name."""
    import re

    key = f"sim-{config.cell.name}" if config.arm.driver == "sim" else f"{config.arm.driver}-{config.arm.host}"
    return re.sub(r"[^A-Za-z0-9._-]", "_", key)


class CellLock(JobLock):
    """One job at a time on a cell's devices (the arm at one address, or one simulated cell),
    whatever runs folder it writes into: ``<lock dir>/<key>.lock``."""

    def __init__(self, config: Any, run: str = ""):
        import tempfile

        folder = Path(os.environ.get(CELL_LOCK_DIR_ENV) or Path(tempfile.gettempdir()) / "fitngp-locks")
        self.key = cell_lock_key(config)
        super().__init__(folder / f"{self.key}.lock", cell=self.key, runs=run)

    def refusal(self, pid: int, where: str, holder: dict[str, Any]) -> str:
        runs = f" writing into {holder['runs']}" if holder.get("runs") else ""
        return (f"the cell {self.key} is in use by another job (pid {pid}{where}{runs}; {self.path}); one job "
                "drives a cell at a time: wait for it to end")
