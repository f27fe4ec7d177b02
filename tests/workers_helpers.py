"""Test-only engine generators and jobs for the worker tests, plus process-table helpers.

Workers import these by name (``"workers_helpers:steps"``): the spawned process gets the test
process's ``sys.path``, which pytest has prepended with ``tests/``.
"""

from __future__ import annotations

import hashlib
import json
import os
import resource
import signal
import time
from pathlib import Path

import numpy as np

from lvstudio.engine.errors import InputError
from lvstudio.engine.events import Event, run_to_end
from lvstudio.workers import shm

# -- engine generators ---------------------------------------------------------------------


def state(n_points: int, n_cells: int, step: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(step)
    return {
        "points": rng.standard_normal((n_points, 3)),
        "quality": rng.random(n_cells),
    }


def steps(n=10, n_points=100, n_cells=100, sleep=0.0, work=0, mesh="coarse", fresh=True):
    """Placement, ``n`` flow steps, done; returns ``{"steps": n, "checksum": ...}``.

    Each step's arrays are a deterministic function of the step number (``fresh=False``: the
    same arrays every step, to measure transport alone); ``work`` is a fixed amount of numpy
    work per step (repetitions of an elementwise pass over the arrays), ``sleep`` a pause.
    """
    yield Event("placement", "placed", 0.05, meta={"mesh": "fine"})
    arrays = state(n_points, n_cells, 0)
    for k in range(1, n + 1):
        if fresh or k == 1:
            arrays = state(n_points, n_cells, k)
        x = arrays["quality"]
        for _ in range(work):
            x = np.sqrt(x * x + 1.0) - 1.0 + arrays["quality"]
        if sleep:
            time.sleep(sleep)
        yield Event(
            "flow",
            f"step {k}",
            progress=k / (n + 1),
            step=k,
            arrays=arrays,
            scalars={"step": float(k), "work": float(x[:1].sum())},
            meta={"mesh": mesh},
        )
    yield Event("done", "done", 1.0, arrays=arrays)
    return {"steps": n, "checksum": checksum(arrays)}


def steps_unobserved(**kw):
    """:func:`steps` run to its end, nothing streamed: (wall s, thread CPU s, result)."""
    t0, c0 = time.perf_counter(), time.thread_time()
    result = run_to_end(steps(**kw))
    return time.perf_counter() - t0, time.thread_time() - c0, result


def checksum(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        h.update(name.encode())
        h.update(np.ascontiguousarray(arrays[name]).tobytes())
    return h.hexdigest()


def big_result(n_points=27_600):
    """No events; returns a dict holding a large array (through shared memory)."""
    yield from ()
    return {"points": state(n_points, 1, 7)["points"]}


def echo_checksum(arrays):
    """Not a generator: the checksum of the arrays it was given."""
    return checksum(arrays)


def loaded_modules():
    """Not a generator: the names of the modules this process has imported."""
    import sys

    return sorted(sys.modules)


def environment(names):
    """Not a generator: this process's values of the environment variables ``names``."""
    return {k: os.environ.get(k) for k in names}


def plain(x=1):
    """Not a generator: returns a value."""
    return {"x": x, "pid": os.getpid()}


def raises(after=2):
    yield from (Event("flow", f"step {k}", step=k) for k in range(1, after + 1))
    raise ValueError(f"boom after {after} steps")


def user_error():
    yield Event("target", "reading")
    raise InputError("heart.off, line 7: expected 3 vertex indices, found 2")


def exits(code=3):
    yield Event("target", "about to exit")
    os._exit(code)


def sigkills_self():
    yield Event("target", "about to be killed")
    os.kill(os.getpid(), signal.SIGKILL)


def exhausts_memory(headroom_mb=150):
    """Caps the address space near its current size, then allocates until MemoryError."""
    with open("/proc/self/statm") as f:
        vm_bytes = int(f.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    limit = vm_bytes + headroom_mb * 2**20
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    yield Event("target", "allocating")
    hoard = []
    while True:
        hoard.append(np.ones(2**22))  # 32 MB each


def sleeps_between_events(n=1000, sleep=0.05):
    """A long run that yields often: stops cooperatively."""
    k = 0
    try:
        for k in range(1, n + 1):
            time.sleep(sleep)
            yield Event("flow", f"step {k}", step=k, meta={"mesh": "fine"})
    finally:
        marker = os.environ.get("LVS_TEST_FINALLY")
        if marker:
            Path(marker).write_text(str(k))
    return k


def sleeps_forever():
    yield Event("target", "going to sleep")
    time.sleep(3600)
    yield Event("done", "woke up")


def spins():
    """Busy-loops without ever yielding again."""
    yield Event("target", "spinning")
    x = 0
    while True:
        x += 1


def writes_forever(path):
    """Stuck inside an atomic write (never yields again)."""
    from lvstudio.engine.atomic import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text("half")
        yield Event("target", "writing")
        time.sleep(3600)


def spins_ignoring_sigterm():
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    yield Event("target", "spinning, deaf to SIGTERM")
    x = 0
    while True:
        x += 1


def warns():
    import logging
    import warnings

    yield Event("target", "about to warn")
    warnings.warn("a python warning", UserWarning, stacklevel=1)
    logging.getLogger("lvstudio.test").warning("a logged warning")
    yield Event("target", "a warning event", level="warning")
    for k in range(1, 6):
        yield Event("flow", f"step {k}", step=k)
    return "ok"


def unpicklable_result():
    yield Event("target", "x")
    return lambda: None


# -- a fake fit_file: same signature, deterministic output, behaviour set by the input -----


def fake_fit_file(
    input_path,
    output_path,
    faces=None,
    labels=None,
    params=None,
    template=None,
    allow_invalid=False,
    on_event=None,
):
    """Stands in for :func:`lvstudio.api.fit_file` in batch, sweep and series tests.

    The input is a text file of ``key=value`` directives: ``sleep=S`` (pause mid-frame, after
    writing ``<output>.pid``), ``fail=always`` (RuntimeError), ``fail=input`` (InputError),
    ``kill=always`` (SIGKILL itself). The output is a small tetrahedral mesh whose points are a
    deterministic function of the input bytes, the parameters, the faces and the template file,
    written with the real writer; the report has the pipeline's layout, with figures that
    depend on ``edge.sigma`` and ``flow.p``.
    """
    from lvstudio.engine.atomic import write_json
    from lvstudio.engine.tetmesh import mean_ratio
    from lvstudio.engine.writers import write_volume_mesh

    input_path, output_path = Path(input_path), Path(output_path)
    text = input_path.read_text()
    spec = dict(item.split("=", 1) for item in text.split() if "=" in item)
    with open(output_path.parent / "runs.log", "a") as log:
        log.write(f"{output_path.name} {os.getpid()}\n")
    output_path.with_suffix(".pid").write_text(str(os.getpid()))
    if "sleep" in spec:
        time.sleep(float(spec["sleep"]))
    if spec.get("fail") == "always":
        raise RuntimeError(f"{input_path.name}: the fake fit failed")
    if spec.get("fail") == "input":
        raise InputError(f"{input_path}: line 1: not a heart")
    if spec.get("kill") == "always":
        os.kill(os.getpid(), signal.SIGKILL)
    flat = params.flat() if params is not None else {}
    h = hashlib.sha256(input_path.read_bytes())
    h.update(json.dumps([flat, faces, labels], sort_keys=True).encode())
    if template is not None:  # a warm start: the mesh itself
        h.update(template.points.tobytes())
        h.update(template.tets.tobytes())
    seed = int.from_bytes(h.digest()[:8], "little")
    mesh = _cube_mesh(seed)
    q = mean_ratio(mesh.points, mesh.tets)
    facets = mesh.boundary_facets()
    write_volume_mesh(
        output_path,
        mesh,
        facets,
        np.zeros(len(facets), np.int32),
        None,
        cell_data={"quality": q},
        forbid=(input_path,),
    )
    sigma, p = flat.get("edge.sigma", 0.1), flat.get("flow.p", 2.0)
    report = fake_report(sigma, p, q)
    write_json(output_path.with_suffix(".report.json"), report)
    return report


def fake_report(sigma: float, p: float, q: np.ndarray) -> dict:
    """The pipeline's report layout with figures made from ``sigma`` and ``p``."""
    h = abs(sigma - 0.1) + 0.01 * p + 0.02
    return {
        "fit": {
            "mean_rel": h / 4,
            "max_rel": h,
            "hausdorff_mesh_to_target_rel": h,
            "hausdorff_target_to_mesh_rel": h * (1.5 if p == 0 else 1.0),
        },
        "volume": {"rel_error": sigma - 0.1},
        "quality": {
            "min": float(q.min()) * (0.5 + 0.1 * p),
            "mean": float(q.mean()),
            "inverted": int(sigma > 0.15 and p == 0),
        },
    }


def _cube_mesh(seed: int):
    """The unit cube as 6 Kuhn tetrahedra, corners jittered by ``seed``."""
    from lvstudio.engine.tetmesh import TetMesh, signed_volumes

    corners = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], float)
    rng = np.random.default_rng(seed)
    pts = corners + 0.05 * rng.standard_normal(corners.shape)
    tets = np.array(
        [[0, 1, 3, 7], [0, 3, 2, 7], [0, 2, 6, 7], [0, 6, 4, 7], [0, 4, 5, 7], [0, 5, 1, 7]]
    )
    vol = signed_volumes(pts, tets)
    tets[vol < 0] = tets[vol < 0][:, [0, 2, 1, 3]]
    return TetMesh(pts, tets)


def write_inputs(folder: Path, specs: dict[str, str]) -> list[Path]:
    """Fake heart inputs ``<name>.off`` holding ``spec`` (see :func:`fake_fit_file`)."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for name, spec in specs.items():
        p = folder / f"{name}.off"
        p.write_text(f"name={name} {spec}\n")
        out.append(p)
    return out


def runs(outdir: Path) -> list[str]:
    """The output names of every fake fit run so far, in order."""
    log = Path(outdir) / "runs.log"
    return [line.split()[0] for line in log.read_text().splitlines()] if log.exists() else []


# -- the process table ---------------------------------------------------------------------


def procstate(pid: int) -> str | None:
    """The process's state letter (``"R"``, ``"S"``, ``"Z"``...), or None if it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    return stat.rsplit(")", 1)[1].split()[0]


def gone(pid: int) -> bool:
    """The process no longer runs (absent, or a zombie nobody has reaped yet)."""
    return procstate(pid) in (None, "Z", "X")


def children(pid: int | None = None) -> dict[int, str]:
    """Live child processes of ``pid`` (default: this process): pid -> command line."""
    pid = os.getpid() if pid is None else pid
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[1]) == pid and fields[0] not in ("Z", "X"):
            out[int(d.name)] = cmd
    return out


def worker_children() -> dict[int, str]:
    """Children that are worker processes (multiprocessing's resource tracker excluded)."""
    return {p: c for p, c in children().items() if "resource_tracker" not in c}


def _leaked_segments(before: set[str]) -> set[str]:
    """Segments made since ``before`` whose creator is dead or one of our children."""
    mine = set(children())
    out = set()
    for name in set(shm.segments()) - before:
        pid = int(name[len(shm.PREFIX) :].split("_", 1)[0])
        if pid in mine or gone(pid):
            out.add(name)
    return out


def assert_clean_afterwards(timeout: float = 3.0):
    """Fixture body: after the test, no new worker child runs and no segment has leaked."""
    before_procs = set(worker_children())
    before_shm = set(shm.segments())
    yield
    deadline = time.monotonic() + timeout
    while True:
        orphans = {p: c for p, c in worker_children().items() if p not in before_procs}
        leaked = _leaked_segments(before_shm)
        if (not orphans and not leaked) or time.monotonic() > deadline:
            break
        time.sleep(0.02)
    assert not orphans, f"processes left behind: {orphans}"
    assert not leaked, f"shared-memory segments left behind: {sorted(leaked)}"
