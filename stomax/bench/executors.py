"""Executors: who runs the shards.  ``local`` (default): worker processes on this machine
(``workers``, default one per core available; with one worker, this process, one shard after
another); ``ray``: one Ray task per shard (``num_gpus=1`` per task when the cluster has GPUs).
Every worker loads the model once and returns its samples, which this process writes as they
arrive.  All sample through :func:`stomax.bench.worker.sample_shard` and store through
:meth:`stomax.bench.store.Store.write_shard`, so they write the same files whatever the number of
workers; the only scheduling is a process pool's (local) or Ray's.
"""
from __future__ import annotations

import os
from typing import Callable, Sequence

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


def check_ray_address(address: str, timeout: float | None = None) -> None:
    """Refuse, within ``timeout`` seconds, a ``HOST:PORT`` (or ``ray://HOST:PORT``) where nothing
    listens, instead of letting Ray retry for a long time.  ``auto`` / ``local`` pass: Ray
    resolves them (and fails fast when there is no local cluster)."""
    import socket

    text = str(address).strip()
    if text in ("auto", "local") or not text or ("://" in text and not text.startswith("ray://")):
        return
    hostport = text.split("://", 1)[-1].rstrip("/")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        raise BenchConfigError(f"--ray-address {address}: expected HOST:PORT (e.g. 10.0.0.5:6379), "
                               "ray://HOST:PORT or auto")
    if timeout is None:
        timeout = float(os.environ.get("STOMAX_RAY_CONNECT_TIMEOUT") or RAY_CONNECT_TIMEOUT)
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            pass
    except socket.timeout:
        raise BenchConfigError(f"--ray-address {address}: no answer within {timeout:g} s; "
                               f"{RAY_ADDRESS_HINT}") from None
    except OSError as exc:
        raise BenchConfigError(f"--ray-address {address}: cannot connect ({exc.strerror or exc}); "
                               f"{RAY_ADDRESS_HINT}") from None


def import_ray():
    try:
        import ray  # noqa: F401
    except ImportError as exc:
        raise BenchConfigError(RAY_INSTALL_HINT) from exc
    return ray


def run_ray(tasks: Sequence[dict], *, plugins: Sequence[str] = (), address: str | None = None,
            num_cpus: int | None = None, progress: bool = True,
            on_done: Callable[[dict], None] | None = None) -> list[dict]:
    """Run ``tasks`` as Ray tasks.  Connects to ``address`` (or ``RAY_ADDRESS``) when given,
    else starts a local Ray with ``num_cpus``.  Workers return their samples and this process
    writes the shards, as they finish; those finished before an error or a kill stay on disk."""
    from .worker import store_shard

    ray = import_ray()
    started_here = False
    if not ray.is_initialized():
        address = address or os.environ.get("RAY_ADDRESS") or None
        kw = {"include_dashboard": False, "log_to_driver": True}
        if address is None and num_cpus is not None:
            kw["num_cpus"] = int(num_cpus)
        if address is not None:
            check_ray_address(address)
        try:
            ray.init(address=address, **kw)
        except (ConnectionError, RuntimeError, ValueError, TimeoutError) as exc:
            raise BenchConfigError(f"--ray-address {address}: could not join the Ray cluster "
                                   f"({type(exc).__name__}: {exc}); {RAY_ADDRESS_HINT}"
                                   if address else f"could not start a local Ray ({type(exc).__name__}: "
                                   f"{exc}); run with --executor local") from exc
        started_here = True
    try:
        gpus = float(ray.cluster_resources().get("GPU", 0))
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
                while pending:
                    ready, _ = ray.wait(list(pending), num_returns=1)
                    for r in ready:
                        t = pending.pop(r)
                        arrays, manifest = ray.get(r)
                        m = store_shard(t, arrays, manifest)
                        bar.update(t["ref"]["count"])
                        manifests.append(m)
                        if on_done is not None:
                            on_done(m)
            except BaseException:
                for r in pending:
                    ray.cancel(r, force=True)
                raise
        return manifests
    finally:
        if started_here:
            ray.shutdown()
