"""Executors: who runs the shards.  ``local`` (default): worker processes on this machine
(``workers``, default one per core available; with one worker, this process, one shard after
another); ``ray``: one Ray task per shard (``num_gpus=1`` per task when the cluster has GPUs).
Every worker loads the model once and returns its samples, which this process writes as they
arrive.  All sample through :func:`stomax.bench.worker.sample_shard` and store through
:meth:`stomax.bench.store.Store.write_shard`, so they write the same files whatever the number of
workers; the only scheduling is a process pool's (local) or Ray's.  :func:`ray_session` joins (or
refuses) the cluster before anything is written; :func:`run_ray` turns Ray failing under a run (a
node, a worker, a lost result, a head that stops answering for ``--ray-timeout``) into
:class:`RayFailure`, which the runner reports in one line with what is safe on disk.
"""
from __future__ import annotations

import contextlib
import os
from typing import Callable, Sequence

from ..errors import StomaxError
from .grid import BenchConfigError

EXECUTORS = ("local", "ray")
RAY_INSTALL_HINT = ("--executor ray needs Ray, which is an optional extra: "
                    "pip install 'stomax[ray]'   (or: pip install 'ray>=2.9')")


def _bar(total: int, desc: str, enabled: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="mol", disable=not enabled, dynamic_ncols=True,
                leave=True, smoothing=0.1)


def default_workers(device: str = "cpu") -> int:
    """The local executor's default: one worker per core this process may use (one on a GPU)."""
    if str(device).startswith("cuda"):
        return 1
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def run_local(tasks: Sequence[dict], adapter, model, *, progress: bool = True,
              labels: dict[str, str] | None = None, on_done: Callable[[dict], None] | None = None,
              workers: int = 1, plugins: Sequence[str] = ()) -> list[dict]:
    """Run ``tasks`` on this machine: with ``workers`` > 1 in that many worker processes (see
    :func:`run_pool`), else here, in order.  A kill loses at most the shards in flight."""
    from .worker import run_shard

    if workers > 1 and len(tasks) > 1:
        return run_pool(tasks, workers=workers, plugins=plugins, progress=progress, on_done=on_done)

    labels = labels or {}
    total = sum(t["ref"]["count"] for t in tasks)
    manifests = []
    with _bar(total, "sampling", progress) as bar:
        for task in tasks:
            seen = [0]

            def tick(k: int, _seen=seen) -> None:
                k = min(int(k), task["ref"]["count"])
                if k > _seen[0]:
                    bar.update(k - _seen[0])
                    _seen[0] = k

            bar.set_postfix_str(f"{labels.get(task['ref']['row_key'], '')} seed {task['ref']['seed']}",
                                refresh=False)
            m = run_shard(adapter, model, task, progress=tick)
            tick(task["ref"]["count"])
            manifests.append(m)
            if on_done is not None:
                on_done(m)
    return manifests


def _local_worker(task: dict, plugins: list, device: str) -> tuple[dict, dict]:
    return _worker(task, plugins, device, "local")


def run_pool(tasks: Sequence[dict], *, workers: int, plugins: Sequence[str] = (), progress: bool = True,
             on_done: Callable[[dict], None] | None = None) -> list[dict]:
    """Sample ``tasks`` in ``workers`` fresh processes (each loads the model once, as a Ray worker
    does); this process writes each shard as it arrives.  Every shard is sampled as the serial
    run samples it (per-molecule seeds, the same threads), so the files are bit-identical."""
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    from ..evaluate._rdkit import _die_with_parent  # a worker ends with this process, even on kill -9
    from .worker import store_shard

    n = min(int(workers), len(tasks))
    pool = ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_die_with_parent, initargs=(os.getpid(),))
    manifests = []
    finished = False
    try:
        with _bar(sum(t["ref"]["count"] for t in tasks), f"sampling ({n} workers)", progress) as bar:
            pending = {pool.submit(_local_worker, dict(t), list(plugins), t.get("device", "cpu")): t
                       for t in tasks}
            while pending:
                done, _ = wait(list(pending), return_when=FIRST_COMPLETED)
                for f in done:
                    t = pending.pop(f)
                    arrays, manifest = f.result()
                    m = store_shard(t, arrays, manifest)
                    bar.update(t["ref"]["count"])
                    manifests.append(m)
                    if on_done is not None:
                        on_done(m)
        finished = True
    finally:
        if not finished:  # an error or Ctrl-C: the shards in flight are not waited for
            for proc in list((getattr(pool, "_processes", None) or {}).values()):
                proc.kill()
        pool.shutdown(wait=finished, cancel_futures=True)
    return manifests


# --------------------------------------------------------------------------- ray

_WORKER_MODELS: dict = {}


def _ray_worker(task: dict, plugins: list, device: str) -> tuple[dict, dict]:
    """Body of one Ray task (runs in a Ray worker process): sample, return (arrays, manifest);
    the driver writes the shard, so workers need no shared filesystem."""
    return _worker(task, plugins, device, "ray")


def _worker(task: dict, plugins: list, device: str, executor: str) -> tuple[dict, dict]:
    """Sample one shard in a worker process (the model loaded once per process)."""
    from ..plugins import get_adapter
    from .worker import load_plugins, sample_shard, set_threads

    load_plugins(plugins)
    set_threads(task.get("threads"), device)
    m = task["model"]
    key = (m["adapter"], m.get("path"), m.get("checkout"), device)
    if key not in _WORKER_MODELS:
        import io

        from .._log import upstream_output

        adapter = get_adapter(m["adapter"])
        with upstream_output(io.StringIO(), "loading the model (worker)"):  # the driver logged it already
            _WORKER_MODELS[key] = (adapter, adapter.load_model(m.get("path"), m.get("checkout"), device))
    adapter, model = _WORKER_MODELS[key]
    task = {**task, "device": device, "executor": executor}
    return sample_shard(adapter, model, task)


RAY_ADDRESS_HINT = ("start the cluster (ray start --head) or fix --ray-address / $RAY_ADDRESS; "
                    "'auto' joins the cluster started on this machine")
#: seconds to wait for a --ray-address to answer before giving up ($STOMAX_RAY_CONNECT_TIMEOUT)
RAY_CONNECT_TIMEOUT = 10.0
#: --ray-timeout: seconds the cluster's head (GCS) may stay unreachable during a run
RAY_TIMEOUT = 30.0
RAY_TOKEN_HINT = ("copy the cluster's token (`ray get-auth-token` on the head node) to "
                  "~/.ray/auth_token on this machine, or point RAY_AUTH_TOKEN_PATH at it (or set "
                  "RAY_AUTH_TOKEN); set RAY_AUTH_MODE=disabled only for a cluster started with it")
#: the HTTP/2 client preface and an empty SETTINGS frame: a Ray head (GCS, gRPC) answers with
#: a SETTINGS frame of its own
_H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"


class BenchRayError(StomaxError, RuntimeError):
    """The Ray cluster cannot be used, or failed under a run (the message says what died, what
    is safe on disk and how to resume)."""


class RayFailure(Exception):
    """Raised by :func:`run_ray` when Ray fails under a run; ``what`` says what died.  The
    runner turns it into a :class:`BenchRayError` counting the shards safe on disk."""

    def __init__(self, what: str):
        super().__init__(what)
        self.what = what


def _connect_timeout(timeout: float | None) -> float:
    if timeout is None:
        timeout = float(os.environ.get("STOMAX_RAY_CONNECT_TIMEOUT") or RAY_CONNECT_TIMEOUT)
    return timeout


def _host_port(address: str) -> tuple[str, int] | None:
    text = str(address).strip()
    if text in ("auto", "local") or not text or ("://" in text and not text.startswith("ray://")):
        return None
    hostport = text.split("://", 1)[-1].rstrip("/")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        raise BenchConfigError(f"--ray-address {address}: expected HOST:PORT (e.g. 10.0.0.5:6379), "
                               "ray://HOST:PORT or auto")
    return host.strip("[]"), int(port)


def _h2_reply(hp: tuple[str, int], timeout: float) -> bytes:
    """Connect to ``hp``, send the HTTP/2 preface and read up to one frame header back within
    ``timeout`` seconds in all.  Raises ``OSError`` (``socket.timeout`` included) when the
    connection itself fails; returns what came back (b"" for nothing or a closed connection)."""
    import socket
    import time

    deadline = time.monotonic() + timeout
    reply = b""
    with socket.create_connection(hp, timeout=timeout) as sock:
        try:
            sock.sendall(_H2_PREFACE)
            while len(reply) < 9 and time.monotonic() < deadline:
                sock.settimeout(max(0.05, deadline - time.monotonic()))
                chunk = sock.recv(9 - len(reply))
                if not chunk:
                    break
                reply += chunk
        except OSError:
            pass
    return reply


def _is_settings(reply: bytes) -> bool:
    return len(reply) >= 9 and reply[3] == 0x04  # an HTTP/2 frame of type SETTINGS


def check_ray_address(address: str, timeout: float | None = None) -> None:
    """Refuse, within ``timeout`` seconds, a ``HOST:PORT`` (or ``ray://HOST:PORT``) where nothing
    listens, or where what listens does not speak gRPC (HTTP/2) as a Ray head does, instead of
    letting Ray retry for many minutes.  ``auto`` / ``local`` pass: Ray resolves them (and
    fails fast when there is no local cluster)."""
    import socket
    import time

    hp = _host_port(address)
    if hp is None:
        return
    timeout = _connect_timeout(timeout)
    t0 = time.monotonic()
    try:
        reply = _h2_reply(hp, timeout)
    except socket.timeout:
        raise BenchConfigError(f"--ray-address {address}: no answer within {timeout:g} s; "
                               f"{RAY_ADDRESS_HINT}") from None
    except OSError as exc:
        raise BenchConfigError(f"--ray-address {address}: cannot connect ({exc.strerror or exc}); "
                               f"{RAY_ADDRESS_HINT}") from None
    if not _is_settings(reply):
        seen = (f"it answered {reply[:24]!r}" if reply else
                f"it sent nothing back within {timeout:g} s" if time.monotonic() - t0 >= timeout
                else "it closed the connection")
        raise BenchConfigError(f"--ray-address {address}: a server listens there but it is not a Ray "
                               f"cluster's head ({seen}; a Ray head answers gRPC); give the head's GCS "
                               "address (`ray start --head` prints it; port 6379 by default)")


def import_ray():
    try:
        import ray  # noqa: F401
    except ImportError as exc:
        raise BenchConfigError(RAY_INSTALL_HINT) from exc
    return ray


def _running_cluster() -> str | None:
    """The address of a Ray cluster recorded on this machine (what ``ray.init()`` would join),
    or None."""
    try:
        from ray._private.services import canonicalize_bootstrap_address

        return canonicalize_bootstrap_address(None)
    except Exception:  # noqa: BLE001 - private helper; without it we only cannot say which
        return None


def _token_source() -> str:
    """Which Ray authentication token this process would send, in words."""
    if os.environ.get("RAY_AUTH_MODE", "").lower() == "disabled":
        return "none: RAY_AUTH_MODE=disabled"
    if os.environ.get("RAY_AUTH_TOKEN"):
        return "the token in RAY_AUTH_TOKEN"
    path = os.environ.get("RAY_AUTH_TOKEN_PATH")
    if path:
        return f"the token in {path} (RAY_AUTH_TOKEN_PATH)" if os.path.isfile(path) else \
            f"none: RAY_AUTH_TOKEN_PATH names {path}, which does not exist"
    default = os.path.join(os.path.expanduser("~"), ".ray", "auth_token")
    return f"the token in {default}" if os.path.isfile(default) else f"no token: there is no {default}"


def _is_auth_error(exc: BaseException, ray) -> bool:
    auth = getattr(ray.exceptions, "AuthenticationError", None)
    text = str(exc).lower()
    return (auth is not None and isinstance(exc, auth)) or "authentication" in text or "unauthenticated" in text


@contextlib.contextmanager
def ray_session(address: str | None = None, num_cpus: int | None = None, *,
                echo: Callable[[str], None] = print, timeout: float | None = None):
    """Join (or start) the Ray this run samples on, for the block; yields its description
    ("the Ray cluster at HOST:PORT", ...).  Everything that can be refused is refused here,
    before the run writes anything into ``--out``:

    * ``address`` (or ``$RAY_ADDRESS``) given: it must answer as a Ray head within
      ``timeout`` seconds (:func:`check_ray_address`); ``num_cpus`` is ignored (the cluster's
      CPUs are its own), with a line saying so;
    * no address and ``num_cpus``: a private local Ray with that many CPUs, even where a
      cluster already runs on this machine;
    * neither: the cluster running on this machine when there is one (a line names it), else a
      local Ray;
    * a cluster that needs an authentication token this process lacks: one line naming the
      settings.

    A Ray this process joined before (``ray.init`` by the caller) is used as it is."""
    ray = import_ray()
    if ray.is_initialized():
        echo("using the Ray this process has already joined")
        yield "ray"
        return
    address = address or os.environ.get("RAY_ADDRESS") or None
    kw: dict = {"include_dashboard": False, "log_to_driver": True}
    running = None
    if address is not None:
        check_ray_address(address, timeout)
        if num_cpus is not None:
            echo(f"--ray-num-cpus {num_cpus} ignored: joining the Ray cluster at {address}, which has "
                 "its own CPUs (leave out --ray-address for a private local Ray of that size)")
        where = f"the Ray cluster at {address}"
    elif num_cpus is not None:
        running = _running_cluster()
        address, kw["num_cpus"] = "local", int(num_cpus)
        where = f"a private local Ray with {num_cpus} CPU(s)"
        echo(f"starting {where}" + (f" (the cluster already running on this machine at {running} is "
                                    "left alone; --ray-address auto joins it)" if running else ""))
    else:
        running = _running_cluster()
        if running:
            echo(f"joining the Ray cluster already running on this machine at {running} "
                 "(--ray-num-cpus N starts a private local Ray instead)")
            where = f"the Ray cluster at {running}"
        else:
            where = "a local Ray"
    saved = {k: os.environ.get(k) for k in _RAY_ENV}
    try:
        # Ray's own GCS reconnect deadline (default 60 s, then it ends the process) must not
        # beat --ray-timeout: stomax's watchdog gives up first, with its one line
        os.environ.update({k: v for k, v in _RAY_ENV.items() if saved[k] is None})
        ray.init(address=address, **kw)
    except Exception as exc:  # noqa: BLE001 - every failed join is one line
        if _is_auth_error(exc, ray):
            raise BenchRayError(f"{where} refused this process: its token authentication does not match "
                                f"(this process sends {_token_source()}); {RAY_TOKEN_HINT}") from exc
        detail = f"{type(exc).__name__}: {_first_line(exc)}"
        if address not in (None, "local"):
            raise BenchConfigError(f"--ray-address {address}: could not join the Ray cluster "
                                   f"({detail}); {RAY_ADDRESS_HINT}") from exc
        if address is None and running:
            raise BenchConfigError(f"could not join {where}, recorded on this machine ({detail}); `ray stop` "
                                   "clears a stale record, --ray-num-cpus N starts a private local Ray") from exc
        raise BenchConfigError(f"could not start {where} ({detail}); run with --executor local") from exc
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
    try:
        yield where
    finally:
        _shutdown(ray)


#: set for ray.init when the user has not: Ray's own GCS deadline, above any --ray-timeout we use
_RAY_ENV = {"RAY_gcs_rpc_server_reconnect_timeout_s": "600"}


def _shutdown(ray, wait: float = 10.0) -> None:
    """``ray.shutdown()``, bounded: with the head gone it can hang on its last RPCs."""
    import threading

    t = threading.Thread(target=ray.shutdown, name="stomax-ray-shutdown", daemon=True)
    t.start()
    t.join(wait)


def _first_line(exc: BaseException, limit: int = 200) -> str:
    text = str(exc).strip()
    line = next((ln.strip() for ln in text.splitlines() if ln.strip()), "")
    return line if len(line) <= limit else line[:limit - 3] + "..."


def describe_ray_failure(exc: BaseException, ray) -> str:
    """What died, in words, for a Ray exception met while waiting for shards."""
    ex = ray.exceptions
    name = type(exc).__name__
    checks = [("LocalRayletDiedError", "this machine's Ray node (its raylet) died"),
              ("NodeDiedError", "a Ray node died"),
              ("WorkerCrashedError", "a Ray worker process died (killed, or out of memory) and the "
                                     "task's retries ran out"),
              ("OwnerDiedError", "the process that owned a shard's result died"),
              ("ObjectReconstructionFailedError", "a shard's result was lost with its node and could "
                                                  "not be rebuilt"),
              ("ObjectLostError", "a shard's result was lost (the node holding it died)"),
              ("ObjectFetchTimedOutError", "a shard's result could not be fetched from its node"),
              ("TaskCancelledError", "a shard's task was cancelled"),
              ("RaySystemError", "Ray failed"),
              ("RayTaskError", "a shard failed in a Ray worker")]
    for cls_name, words in checks:
        cls = getattr(ex, cls_name, None)
        if cls is not None and isinstance(exc, cls):
            if cls_name == "RayTaskError":
                cause = getattr(exc, "cause", None)
                if cause is not None:
                    return f"{words} ({type(cause).__name__}: {_first_line(cause)})"
            return f"{words} ({name}: {_first_line(exc)})"
    return f"Ray failed ({name}: {_first_line(exc)})"


def _gcs_answers(address: str | None, timeout: float = 2.0) -> bool:
    """Whether the head's GCS answers gRPC (an HTTP/2 SETTINGS frame) within ``timeout``
    seconds: a dead, stopped or unreachable head does not (None: unknown address, say yes)."""
    hp = _host_port(address) if address else None
    if hp is None:
        return True
    try:
        return _is_settings(_h2_reply(hp, timeout))
    except OSError:
        return False


def run_ray(tasks: Sequence[dict], *, plugins: Sequence[str] = (), progress: bool = True,
            timeout: float = RAY_TIMEOUT, on_done: Callable[[dict], None] | None = None,
            poll: float = 1.0) -> list[dict]:
    """Run ``tasks`` as Ray tasks on the Ray this process has joined (:func:`ray_session`).
    Workers return their samples and this process writes the shards as they finish; those
    finished before an error or a kill stay on disk.  Ray failing under the run (a node, its
    raylet, a worker or a result lost after Ray's own retries; the head unreachable for
    ``timeout`` seconds) raises :class:`RayFailure`; a stomax error in a worker is raised as it
    is."""
    import time

    from .worker import store_shard

    ray = import_ray()
    try:
        gcs = ray.get_runtime_context().gcs_address
    except Exception:  # noqa: BLE001
        gcs = None
    try:
        gpus = float(ray.cluster_resources().get("GPU", 0))
    except Exception as exc:  # noqa: BLE001
        raise RayFailure(describe_ray_failure(exc, ray)) from exc
    if gpus >= 1:
        remote = ray.remote(num_gpus=1, num_cpus=1)(_ray_worker)
        device = "cuda"
    else:
        remote = ray.remote(num_cpus=1)(_ray_worker)
        device = "cpu"
    pending = {remote.remote(dict(t), list(plugins), device): t for t in tasks}
    manifests = []
    with _bar(sum(t["ref"]["count"] for t in tasks), f"sampling (ray, {device})", progress) as bar:
        try:
            lost_since = None
            while pending:
                try:
                    ready, _ = ray.wait(list(pending), num_returns=1, timeout=poll)
                except ray.exceptions.RayError as exc:
                    raise RayFailure(describe_ray_failure(exc, ray)) from exc
                if not ready:
                    if _gcs_answers(gcs, min(2.0, max(0.2, timeout / 4))):
                        lost_since = None
                    else:
                        lost_since = lost_since or time.monotonic()
                        if time.monotonic() - lost_since >= timeout:
                            pending.clear()  # nothing to cancel on a head that is gone
                            raise RayFailure(f"the Ray cluster's head (GCS at {gcs}) stopped answering "
                                             f"for {timeout:g} s (--ray-timeout)")
                    continue
                for r in ready:
                    t = pending.pop(r)
                    try:
                        arrays, manifest = ray.get(r)
                    except ray.exceptions.RayError as exc:
                        cause = getattr(exc, "cause", None)
                        if isinstance(cause, StomaxError):
                            raise cause from None
                        raise RayFailure(describe_ray_failure(exc, ray)) from exc
                    m = store_shard(t, arrays, manifest)
                    bar.update(t["ref"]["count"])
                    manifests.append(m)
                    if on_done is not None:
                        on_done(m)
        except BaseException:
            for r in pending:
                with contextlib.suppress(Exception):
                    ray.cancel(r, force=True)
            raise
    return manifests
