"""The study's jobs (orchestration.study): its configuration, one job per (n, kind, sequence,
strategy[, rule, model]), each job's scenario and run, the metrics read back from its database,
and the pool (or loop, or an existing Dask cluster) that runs them with a cache (a complete database
is not run again)."""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import multiprocessing
import os
import signal
import sqlite3
import threading
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from common.scenario import config

STRATEGIES = ("none", "greedy", "accg", "tccg")
LABEL = {"none": "none", "greedy": "greedy", "accg": "ACCG", "tccg": "TCCG"}
KINDS = ("random", "same")

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StudyConfig:
    sizes: tuple = (5, 6, 7)
    sequences: int = 20
    strategies: tuple = STRATEGIES
    kinds: tuple = KINDS
    T: int = 300
    every: int = 50
    L: int = 15
    n_e: int = 1
    base_seed: int = 1000
    fusion: str = "paper"  # the rule of the tables and claims: paper | hybrid | authors
    compare_fusion: str = ""  # a second rule run on the same sequences and compared in the report
    model: str = "paper"  # the filters' prediction model (target.model): paper | ekf
    preset: str = "paper"  # paper (paper-n{n}, every / T / L as above) | journal (journal-n{n}'s schedule)

    @property
    def fusions(self) -> tuple:
        return (self.fusion,) + ((self.compare_fusion,) if self.compare_fusion and self.compare_fusion != self.fusion
                                 else ())


#: scenario changes a job may carry (``Job.variant``, issue 16's ablations), on top of its preset's
VARIANTS = {
    "noloop": {"team": {"authors_self_loop": "never"}},  # the authors' rule without its self-loop
    "nosynth": {"formation": {"synthesize": False}},  # no formation synthesis after a reconfiguration
    "complete": {"team": {"initial_graph": "complete"}},  # a complete graph from the start
}


@dataclass(frozen=True)
class Job:
    n: int
    kind: str
    seq: int
    strategy: str
    fusion: str = "paper"
    model: str = "paper"
    preset: str = "paper"
    variant: str = ""  # a key of VARIANTS, or "" (none)

    @property
    def name(self) -> str:
        suffix = (("" if self.fusion == "paper" else f"-{self.fusion}")
                  + ("" if self.model == "paper" else f"-{self.model}")
                  + (f"-{self.variant}" if self.variant else ""))
        prefix = "" if self.preset == "paper" else f"{self.preset}-"
        return f"{prefix}n{self.n}-{self.kind}-s{self.seq:02d}-{self.strategy}{suffix}"

    def meta(self) -> str:
        """The job as recorded in its run database (``preset`` only when not the paper's, so a
        paper job records what it recorded before presets existed)."""
        d = asdict(self)
        if self.preset == "paper":
            del d["preset"]
        if not self.variant:
            del d["variant"]
        return json.dumps(d)

    def scenario_overrides(self) -> dict:
        """Scenario sections this job sets on top of :func:`job_scenario`'s: its ablation
        variant's (:data:`VARIANTS`), or a subclass's extra factors
        (:class:`orchestration.study_grid.GridJob`); none for the study's own jobs."""
        return VARIANTS[self.variant] if self.variant else {}


def jobs(cfg: StudyConfig) -> list[Job]:
    return [Job(n, kind, seq, strat, fusion, cfg.model, cfg.preset)
            for fusion in cfg.fusions for n in cfg.sizes for kind in cfg.kinds
            for seq in range(cfg.sequences) for strat in cfg.strategies]


#: sequences below this keep the seed ``base + 100 n + seq`` that every recorded study used
SEQ_BLOCK = 100
#: where the seeds of sequences >= SEQ_BLOCK start above the base, clear of every ``100 n + seq``
HIGH_SEEDS = 10**9


def job_seed(base: int, n: int, seq: int) -> int:
    """The scenario seed of sequence ``seq`` of team size ``n``: distinct for every (n, seq).

    ``base + 100 n + seq`` alone would give (n, 100) the seed of (n + 1, 0), so two team sizes
    would share a deterioration sequence. It is kept below :data:`SEQ_BLOCK` sequences (the
    recorded studies' seeds stay what they were); sequences from it on take seeds of their own,
    ``base + HIGH_SEEDS + n * 10**6 + seq`` (``seq`` < 10**6: the study's run count bounds it).
    """
    if seq < SEQ_BLOCK:
        return base + SEQ_BLOCK * n + seq
    return base + HIGH_SEEDS + n * 10**6 + seq


def job_scenario(cfg: StudyConfig, job: Job) -> config.Scenario:
    seed = job_seed(cfg.base_seed, job.n, job.seq)
    # the journal presets carry their own event schedule (first event at 1, every journal_every(n))
    det: dict = {"mode": job.kind} if job.preset == "journal" else {"mode": job.kind, "every": cfg.every}
    if job.kind == "same":
        det["robot"] = int(np.random.default_rng(seed).integers(job.n))
    overrides = {"team": {"n": job.n, "L": cfg.L}, "time": {"T": cfg.T}, "deterioration": det,
                 "reconfig": {"strategy": job.strategy, "n_e": cfg.n_e}, "run": {"seed": seed}}
    if job.fusion != "paper":
        overrides["team"]["fusion"] = job.fusion
    if job.fusion == "authors":  # their protocol measures without noise (issue 16)
        overrides["sensing"] = {"noise_free": True}
    if job.model != "paper":
        overrides["target"] = {"model": job.model}
    for section, fields in job.scenario_overrides().items():
        overrides[section] = {**overrides.get(section, {}), **fields}
    return config.load(f"{job.preset}-n{job.n}", overrides)


def event_epochs(cfg: StudyConfig, n: int, kind: str) -> list[int]:
    """The epochs of the deterioration events of (n, kind): the same for every sequence and
    strategy (only the robots differ), read from the jobs' own schedule."""
    from target_sim.schedule import deterioration_schedule

    scenario = job_scenario(cfg, Job(n, kind, 0, "none", cfg.fusion, cfg.model, cfg.preset))
    return sorted({k for k, _ in deterioration_schedule(scenario, np.random.default_rng(0))})


def supported_sizes(preset: str = "paper") -> tuple[int, ...]:
    """The team sizes a study of ``preset`` can run: a job's scenario is the preset
    ``{preset}-n{n}`` (:func:`job_scenario`), and only these exist."""
    import re

    return tuple(sorted(int(m.group(1)) for name in config.PRESETS if (m := re.fullmatch(rf"{preset}-n(\d+)", name))))


#: runs a study may hold: the paper study's 480 take about 7 min on two workers here, so this is
#: about a day; a --sequences past it (a typo, an extra 0) used to build the job list until memory ran out
MAX_RUNS = 100_000


def run_count(cfg: StudyConfig) -> int:
    """How many runs :func:`jobs` gives for ``cfg``, without making them."""
    return len(cfg.fusions) * len(cfg.sizes) * len(cfg.kinds) * cfg.sequences * len(cfg.strategies)


def check_study(cfg: StudyConfig, workers: int | None = None) -> None:
    """:class:`~common.errors.UsageError` naming the option of a study that cannot run, or whose
    report would be empty, before any job starts (a worker's error would come only after the
    pool started): counts below 1, more than MAX_RUNS runs, strategies without ``none`` (the
    baseline of every improvement), a value given twice in a list option (:func:`check_distinct`),
    team sizes without a preset (:func:`supported_sizes`), and a T that ends before the first
    deterioration event (no event window: every improvement in the log unit would be nan)."""
    from common.errors import UsageError

    for flag, v in (("--sequences", cfg.sequences), ("--T", cfg.T), ("--every", cfg.every), ("--workers", workers)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise UsageError(flag, f"must be an integer >= 1, got {v!r}")
    check_distinct("--sizes", cfg.sizes)
    check_distinct("--strategies", cfg.strategies)
    runs = run_count(cfg)
    if runs > MAX_RUNS:
        def many(count: int, one: str, more: str) -> str:
            return f"{count} {one if count == 1 else more}"

        per = runs // cfg.sequences
        parts = " × ".join([many(len(cfg.sizes), "size", "sizes"), many(len(cfg.kinds), "kind", "kinds"),
                            many(len(cfg.strategies), "strategy", "strategies"),
                            many(len(cfg.fusions), "fusion rule", "fusion rules")])
        raise UsageError("--sequences", f"{cfg.sequences} make {runs} runs ({parts}: {per} runs a sequence), more "
                                        f"than the {MAX_RUNS} a study holds: give at most {MAX_RUNS // per}")
    if "none" not in cfg.strategies:
        raise UsageError("--strategies", "every improvement is measured against none (no reconfiguration), "
                                         f"which {' '.join(cfg.strategies)} leaves out: add none")
    sizes = supported_sizes(cfg.preset)
    bad = [n for n in cfg.sizes if n not in sizes]
    if bad:
        raise UsageError("--sizes", f"no preset {cfg.preset}-n{bad[0]} (each job's scenario is its preset): the "
                                    f"{cfg.preset} presets are n = {', '.join(map(str, sizes))}")
    for n in cfg.sizes:
        for kind in cfg.kinds:
            if not event_epochs(cfg, n, kind):
                det = job_scenario(cfg, Job(n, kind, 0, "none", cfg.fusion, cfg.model, cfg.preset)).deterioration
                first = det.first or det.every
                how = f"--every {cfg.every}" if cfg.preset == "paper" else f"the {cfg.preset} schedule"
                raise UsageError("--T", f"{cfg.T} ends before the first deterioration event (epoch {first}, "
                                        f"{how}): no event to measure; give --T > {first}"
                                        + (" or a smaller --every" if cfg.preset == "paper" else ""))


def check_distinct(flag: str, values) -> None:
    """:class:`~common.errors.UsageError` naming ``flag`` when one of its ``values`` is given more
    than once: two jobs of the same name would write the same cache file at the same time."""
    from collections import Counter

    from common.errors import UsageError

    for value, count in Counter(values).items():
        if count > 1:
            raise UsageError(flag, f"{value} given {'twice' if count == 2 else f'{count} times'}: give each value once")


def check_cache(cfg: StudyConfig, todo: list[Job], out: Path) -> None:
    """A complete database in ``out`` is reused only for the scenario it was recorded for: one of
    another study (another T, L, schedule, ...) raises :class:`~common.errors.UsageError` naming
    the first field that differs, before anything runs, and nothing is overwritten."""
    import json

    from common.errors import UsageError
    from orchestration.resolve import resolve
    from orchestration.rundb import open_existing

    for job in todo:
        path = out / "runs" / f"{job.name}.sqlite"
        if not path.exists():
            continue
        if path.is_dir():  # sqlite3 cannot open it: a traceback from the connect, not from meta()
            raise UsageError("--out", f"{path} is a directory, not a run database: remove it to run its job "
                                      "again, or use another --out")
        db = open_existing(path)
        try:
            meta = db.meta()
        except sqlite3.DatabaseError as exc:  # truncated, empty, not SQLite: never overwritten unasked
            why = "an empty file" if path.stat().st_size == 0 else str(exc)
            raise UsageError("--out", f"{path} is not a run database this version can read ({why}): remove it "
                                      "to run its job again, or use another --out") from None
        finally:
            db.conn.close()
        if meta.get("complete") != "1" or "scenario" not in meta:
            continue
        want = resolve(job_scenario(cfg, job)).to_dict()
        have = json.loads(meta["scenario"])
        for section in sorted(set(want) | set(have)):
            a, b = have.get(section), want.get(section)
            if a == b:
                continue
            fields = sorted(set(a or {}) | set(b or {})) if isinstance(a, dict) and isinstance(b, dict) else [""]
            diff = next(f for f in fields if (a or {}).get(f) != (b or {}).get(f)) if fields != [""] else ""
            name = f"{section}.{diff}" if diff else section
            got = (a or {}).get(diff) if diff else a
            raise UsageError("--out", f"{path} was recorded for another study ({name} = {got!r} there, "
                             f"{(b or {}).get(diff) if diff else b!r} here): use another --out, or remove it")


def run_job(cfg: StudyConfig, job: Job, out: Path) -> dict:
    """Run one job unless its database is complete; return its per-epoch metrics."""
    from orchestration.engine import run_in_memory
    from orchestration.rundb import open_existing

    path = out / "runs" / f"{job.name}.sqlite"
    if path.exists():
        db = open_existing(path)
        if db.meta().get("complete") == "1":
            metrics = job_metrics(db)
            db.conn.close()
            return metrics
        db.conn.close()
    tmp = path.with_suffix(".partial")
    try:
        run = run_in_memory(job_scenario(cfg, job), tmp)
        run.db.set_meta("complete", "1")
        run.db.set_meta("job", job.meta())
        metrics = job_metrics(run.db)
        run.db.close()
        if run.db.failure is not None:  # "complete" not written: never cached as complete
            from common.errors import StorageError

            raise StorageError(f"the run database could not be written at the end of the run: {run.db.failure}")
        os.replace(tmp, path)
    except BaseException:  # interrupted, a full disk: the half-written run goes (on a full disk it holds space)
        _remove_partial(out, job)
        raise
    return metrics


def _remove_partial(out: Path, job: Job) -> None:
    """A job's half-written run database and its SQLite journal, if any."""
    base = out / "runs" / f"{job.name}.partial"
    for path in (base, base.with_name(base.name + "-journal"), base.with_name(base.name + "-wal")):
        try:
            path.unlink(missing_ok=True)
        except OSError:
            pass


def runs_line(runs: int, cached: int, wall_time: float) -> str:
    """The report's count of runs and its wall time, which covers only the runs this command ran:
    a resumed study loads ``cached`` of them from the cache of an earlier one."""
    if not cached:
        return f"{runs} runs, wall time {wall_time:.0f} s"
    return (f"{runs} runs: {runs - cached} run by this command in a wall time of {wall_time:.0f} s, "
            f"{cached} from the cache of an earlier one")


def coverage_series(db) -> np.ndarray:
    """Coverage of eq. (obj-coverage) of the robots' poses at every epoch."""
    from base_station.formation import FormationProblem, coverage

    px, py, pz = db.per_epoch("px"), db.per_epoch("py"), db.per_epoch("pz")
    scenario = json.loads(db.meta()["scenario"])
    n = px.shape[1]
    d_sen = scenario["sensing"]["d_sen"]
    prob = FormationProblem(adjacency=np.zeros((n, n), bool), d_s=scenario["formation"]["d_s"],
                            d_mc=scenario["formation"]["d_mc"], d_sen=np.broadcast_to(np.asarray(d_sen, float), (n,)),
                            box_min=np.asarray(scenario["formation"]["box_min"], float),
                            box_max=np.asarray(scenario["formation"]["box_max"], float),
                            target=np.zeros(3), must_see=np.zeros(n, bool))
    return np.array([coverage(prob, np.column_stack([px[k], py[k], pz[k]])) for k in range(px.shape[0])])


def job_metrics(db) -> dict:
    tr = db.per_epoch("trace_P")
    err = db.per_epoch("err")
    with np.errstate(divide="ignore"):
        log_err = np.log(err)
    return {
        "max_trace_P": np.nanmax(tr, axis=1).tolist(),
        "max_error": np.nanmax(err, axis=1).tolist(),
        # exp of the per-robot mean of ln(error): ln of it is the authors' per-epoch error value
        "gmean_error": np.exp(np.nanmean(log_err, axis=1)).tolist(),
        "central_trace_P": db.centralized_column("trace_P").tolist(),
        "mean_nees": np.nanmean(db.per_epoch("nees"), axis=1).tolist(),
        "central_nees": db.centralized_column("nees").tolist(),
        "coverage": coverage_series(db).tolist(),
        "events": [(e["k"], e["robot"], e["status"]) for e in db.events()],
        "solve_times": [e["solve_time"] for e in db.events()],
    }


def run_all(cfg: StudyConfig, out: Path, workers: int | None = None, progress: bool = True,
            scheduler: str | None = None, todo: list[Job] | None = None,
            then: Callable[[dict], None] | None = None, identity: dict | None = None) -> dict:
    """Run (or load) every job (of ``cfg``, or those of ``todo``); returns {job name: metrics}.
    ``then(results)`` is called before ``out`` is released (:func:`_lock_out`): the report.
    The jobs go to a local process pool of ``workers`` (a plain loop for 1), or, with
    ``scheduler`` (a Dask scheduler's address), to that existing cluster: see :func:`_run_on_cluster`.
    An ``out`` that cannot be a folder, or a scheduler that does not answer, is a
    :class:`~common.errors.UsageError` before anything is written. ``identity`` (what made the
    report: the command and its configuration) is checked against the one of a report already in
    ``out`` (:func:`check_report_of`) and written with the report, after ``then``."""
    from tqdm import tqdm

    from orchestration.preflight import check_out

    todo = jobs(cfg) if todo is None else todo
    client = _client(scheduler) if scheduler else None  # first: a scheduler nobody answers at leaves nothing
    lock = None
    try:
        check_out(out)
        if (out / "runs").exists() and not (out / "runs").is_dir():  # mkdir's FileExistsError was a traceback
            from common.errors import UsageError

            raise UsageError("--out", f"{out / 'runs'} is not a directory: the study keeps its runs there; remove "
                                      "it, or use another --out")
        lock = _lock_out(out)
        (out / "runs").mkdir(exist_ok=True)
        check_cache(cfg, todo, out)
        if identity is not None:
            check_report_of(out, identity)
        results: dict = {}
        workers = workers or os.cpu_count() or 1
        with tqdm(total=len(todo), unit="run", desc="study", disable=not progress) as bar:
            if client is not None:
                _run_on_cluster(cfg, todo, out, client, results, bar)
            elif workers == 1:
                for job in todo:
                    results[job.name] = run_job(cfg, job, out)
                    bar.update(1)
            else:
                # spawn, not fork: a parent that has a Zenoh session open must never fork
                pool = _pool(workers)
                try:
                    with _workers_ignore_sigint():  # the workers are started by the first submits
                        futures = {pool.submit(run_job, cfg, job, out): job for job in todo}
                    for fut in as_completed(futures):
                        results[futures[fut].name] = fut.result()
                        bar.update(1)
                except BaseException:
                    # interrupted or a run failed: stop the workers now, keep what is cached
                    children = multiprocessing.active_children()
                    for child in children:
                        child.terminate()
                    for child in children:  # gone before the caller says so: no orphan left running
                        child.join(10)
                    for job in todo:  # what the stopped workers had half written (their own cleanup never ran)
                        _remove_partial(out, job)
                    # then the pool, waiting for its manager thread (it sees its workers gone and
                    # ends): left running (shutdown(wait=False)), it raced the interpreter's exit
                    # hook on their wake-up pipe, and a loaded machine printed 'Exception ignored
                    # in threading._shutdown ... OSError: handle is closed' after the study's line
                    pool.shutdown(wait=True, cancel_futures=True)
                    raise
                pool.shutdown()
        if then is not None:
            then(results)
        if identity is not None:
            from orchestration.files import write_text

            write_text(out / REPORT_OF, json.dumps(identity, indent=1) + "\n")
    finally:
        if lock is not None:
            lock.close()  # the lock goes with it (and with the process, however it ends)
        if client is not None:
            client.close()
    return results


LOCK_FILE = ".study.lock"
#: what made the report in an ``out`` folder: {"study": its command, "config": its configuration, ...}
REPORT_OF = "study.json"


def check_report_of(out: Path, identity: dict) -> None:
    """:class:`~common.errors.UsageError` when ``out`` holds the report of another study (another
    command, or the same with another configuration): its report, tables and figures would be
    replaced, or mixed with this one's (a grid's report.md beside a study's claims.json), with no
    word. The same study again (a resume) goes on; so does an ``out`` without a record."""
    from common.errors import UsageError

    try:
        have = json.loads((out / REPORT_OF).read_text(encoding="utf-8"))
    except (OSError, ValueError):  # none (a new out, an earlier version's), or unreadable: nothing to keep
        return
    want = json.loads(json.dumps(identity))  # tuples as the record has them: lists
    if not isinstance(have, dict) or have == want:
        return
    if have.get("study") != want.get("study"):
        what = f"of {have.get('study')!r}, not {want.get('study')!r}"
    else:
        a, b = have.get("config"), want.get("config") or {}
        a = a if isinstance(a, dict) else {"config": a}  # a record edited by hand: another study's
        diff = [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        if diff:
            what = f"of another study ({diff[0]} = {a.get(diff[0])!r} there, {b.get(diff[0])!r} here)"
        else:
            key = next(k for k in sorted(set(have) | set(want)) if have.get(k) != want.get(k))
            what = f"of another study ({key} = {have.get(key)!r} there, {want.get(key)!r} here)"
    raise UsageError("--out", f"{out} holds the report {what}, which this one would replace: use another "
                              f"--out (copy its runs/ there to reuse the runs they share), or remove "
                              f"{out / REPORT_OF} to replace that report")


def _lock_out(out: Path):
    """Hold ``out`` for this study (an exclusive ``flock`` on ``out/.study.lock``, which the
    kernel releases when the process ends, however it ends). A second study (or grid) on the same
    ``out`` while one runs is a UsageError: it would rewrite the run files the first is writing
    (a run database is replaced when it is opened) and the report."""
    import fcntl

    from common.errors import UsageError

    fh = open(out / LOCK_FILE, "a+")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):  # a file system without locks: go on unguarded
            log.warning("%s cannot be locked (%s): a second study on this --out would not be refused",
                        out / LOCK_FILE, exc.strerror)
            return fh
        fh.seek(0)  # held: say by whom
        holder = fh.read().strip()
        fh.close()
        raise UsageError("--out", f"{out} is in use by another study{f' (pid {holder})' if holder else ''}: "
                                  "wait for it to end, or give another --out") from None
    fh.seek(0)
    fh.truncate()
    fh.write(f"{os.getpid()}\n")
    fh.flush()
    return fh


def _pool(workers: int) -> ProcessPoolExecutor:
    """The study's process pool: spawned workers (a parent that has a Zenoh session open must
    never fork), each of which ends when the study's process is gone (:func:`_exit_with_parent`)."""
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_exit_with_parent, initargs=(os.getpid(),))


def _exit_with_parent(parent: int) -> None:
    """Pool initializer: a thread that ends this worker (exit code 1, its job's ``.partial`` left
    for the rerun to replace) once its parent, the study, is gone. A study killed outright
    (SIGKILL, the OOM killer) cannot stop its workers, and they waited for their next job for
    ever: each holds both ends of the pool's queue, so it never sees an end of file."""
    import time

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="study-parent-watch", daemon=True).start()


@contextlib.contextmanager
def _workers_ignore_sigint():
    """SIGINT ignored while the pool's workers are started, so that they inherit it ignored: a
    Ctrl-C reaches the terminal's whole process group, and the parent alone ends the study (it
    stops the workers), without a KeyboardInterrupt traceback of each worker. Only on the main
    thread (the only one that may set a handler); the parent's handler is back at the end."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, before)


#: seconds a Dask scheduler has to answer (Dask's own default is 30)
SCHEDULER_TIMEOUT = 10.0


def _client(scheduler: str):
    """A client of the Dask scheduler at ``scheduler``, or UsageError naming ``--scheduler`` (not
    installed, not an address, a TCP address where nothing listens: at once; nobody answers within
    ``SCHEDULER_TIMEOUT``). Dask is imported here only, so nothing else needs it installed."""
    import socket

    from common.errors import UsageError

    try:
        from distributed import Client
        from distributed.comm import parse_address, parse_host_port
    except ImportError:
        raise UsageError("--scheduler", "needs dask.distributed, the dask extra: pip install -e '.[dask]'") from None
    try:
        scheme, where = parse_address(scheduler)
        if scheme in ("tcp", "tls"):  # a refused connection is known at once; Dask would retry for its timeout
            socket.create_connection(parse_host_port(where), timeout=SCHEDULER_TIMEOUT).close()
    except Exception as exc:  # OSError: a timeout, a refused connection; ValueError: no address
        raise UsageError("--scheduler", f"cannot reach the Dask scheduler at {scheduler} ({exc})") from None
    # Dask's timeout bounds the connection, not the handshake: a service that accepts and never
    # answers (another program's port) would hold Client() for ever, so it is built on a thread
    # of its own (a daemon: a hung one does not hold the interpreter at exit) and waited for
    made: dict = {}

    def connect() -> None:
        try:
            made["client"] = Client(scheduler, timeout=SCHEDULER_TIMEOUT)
        except Exception as exc:  # whatever Dask makes of a port where another service answers
            made["error"] = exc

    thread = threading.Thread(target=connect, name="dask-connect", daemon=True)
    thread.start()
    thread.join(SCHEDULER_TIMEOUT + 2.0)
    if "client" in made:
        return made["client"]
    if "error" in made:
        raise UsageError("--scheduler", f"cannot reach the Dask scheduler at {scheduler} ({made['error']})") from None
    raise UsageError("--scheduler", f"nothing at {scheduler} answered as a Dask scheduler within "
                                    f"{SCHEDULER_TIMEOUT:.0f} s (another service's port?)")


def _run_on_cluster(cfg: StudyConfig, todo: list[Job], out: Path, client, results: dict, bar) -> None:
    """The same jobs (``run_job``, hence the same cache and resume) on an existing Dask cluster
    (``dask.distributed``) through ``client``. ``out`` must be a path every worker sees as the same
    directory (a shared file system mounted at the same place), and the workers need this
    package installed, of the same version: each worker writes its job's
    database there, and a complete one is not run again. On an interrupt or a failed job the
    futures are cancelled (what is cached stays); the caller closes the client."""
    from distributed import as_completed

    futures: dict = {}
    try:
        # pure=False: a job is a run with side effects (its database), never deduplicated by key;
        # the workers import run_job from their own installed copy of this package
        futures = {client.submit(run_job, cfg, job, out.resolve(), pure=False): job
                   for job in todo}
        for fut in as_completed(futures):
            results[futures[fut].name] = fut.result()
            bar.update(1)
    except BaseException:
        client.cancel(list(futures))
        raise


#: errno of an OSError that means the disk cannot take the study's files (full, quota, read-only, too big)
STORAGE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG)
#: ... and that means a directory stands where the report writes a file (report.md, a figure)
WRITE_ERRNOS = STORAGE_ERRNOS + (errno.EISDIR,)


def cached(todo: list[Job], out: Path) -> int:
    """How many of ``todo`` have their complete database in ``out`` (a run's file gets its name
    only once complete: :func:`run_job`)."""
    return sum((out / "runs" / f"{job.name}.sqlite").exists() for job in todo)


def run_from_cli(cfg: StudyConfig, out: Path, workers: int | None, quiet: bool, scheduler: str | None,
                 todo: list[Job] | None, report, identity: dict | None = None) -> int:
    """What the study command lines (orchestration.study, orchestration.study_grid) share:
    :func:`run_all`, then ``report(results, wall_time, from_cache)`` (it writes the report and
    returns its path, printed; ``from_cache``: how many runs came from the cache, which the wall
    time does not cover); ``identity``: see :func:`run_all`; the exit code. Every way it can end
    short is one line on stderr: a usage error (an --out that is a file, a cache of another study,
    the report of another study, a scheduler nobody answers at) or a job's scenario error, exit 2;
    Ctrl-C or SIGTERM, exit 1, and a disk that cannot take the runs or the report (full,
    read-only, a directory in the place of one of its files), exit 3: the workers stopped, the
    complete runs kept (a rerun resumes from them) and counted."""
    import sys
    import time

    from common.errors import ConfigError, StorageError
    from orchestration.processes import on_signals, restore_signals

    todo = jobs(cfg) if todo is None else todo
    previous = on_signals()  # the launcher's: SIGINT/SIGTERM interrupt once, a second one is ignored
    t0 = time.perf_counter()
    from_cache = cached(todo, out)
    try:
        written: list = []  # the report's path, written while out is still this study's
        run_all(cfg, out, workers, progress=not quiet, scheduler=scheduler, todo=todo, identity=identity,
                then=lambda results: written.append(report(results, time.perf_counter() - t0, from_cache)))
        path = written[0]
    except ConfigError as exc:  # UsageError among them
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"study interrupted: {cached(todo, out)} of {len(todo)} runs cached in {out}; "
              "run the same command again to resume", file=sys.stderr)
        return 1
    except (StorageError, OSError) as exc:
        if isinstance(exc, OSError) and exc.errno not in WRITE_ERRNOS:
            raise
        reason = (str(exc) if isinstance(exc, StorageError)
                  else f"{exc.strerror} ({exc.filename})" if exc.filename else f"{exc.strerror} (writing in {out})")
        print(f"study stopped: {reason}; {cached(todo, out)} of {len(todo)} runs cached in {out}", file=sys.stderr)
        return 3
    finally:
        restore_signals(previous)
    print(f"report: {path}")
    return 0
