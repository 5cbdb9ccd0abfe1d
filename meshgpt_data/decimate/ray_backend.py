"""Running the decimate stage's models as Ray core tasks on an existing cluster.

Each task processes one model through :func:`meshgpt_data.decimate.worker.run_isolated`: inside the Ray
worker a private one-process pebble pool runs Blender, so a segfault or a hang costs that model
(``crashed`` / ``timeout``) exactly as in a local run, and Ray itself retries a task whose Ray
worker or node died (``max_retries``). Results come back to the driver, which alone writes the
dataset: the output is the same as a local run's.
"""

from __future__ import annotations

from collections.abc import Callable

from ..formats.results import ModelResult
from .config import DecimateConfig
from .discovery import ModelEntry
from .worker import WorkerFn, run_isolated, windowed

#: Ray retries a task this many times when its worker process or node dies.
MAX_RETRIES = 3


class _NeverRaised(Exception):
    """Stands in for ``ray.exceptions.AuthenticationError`` on Ray releases without it."""


def token_help(address: str | None) -> str:
    """One line telling a ``--ray`` user how to give this driver the cluster's token."""
    return (
        f"the Ray cluster at {address!r} refused this driver's authentication: copy the token that "
        "`ray get-auth-token` prints on the head node into ~/.ray/auth_token here, or point "
        "RAY_AUTH_TOKEN_PATH at a file holding it (or set RAY_AUTH_TOKEN); if the cluster runs "
        "with RAY_AUTH_MODE=disabled, set RAY_AUTH_MODE=disabled here too (docs/data_pipeline.md, Ray clusters)"
    )


def _task(entry: ModelEntry, source_root: str, config: DecimateConfig, worker_fn: WorkerFn):
    return run_isolated(entry, source_root, config, worker_fn)


def _probe(memory: int = 0) -> dict:
    from .worker import make_pool, probe

    pool = make_pool(1, None, memory)
    try:
        return pool.schedule(probe).result(timeout=300)
    finally:
        pool.stop()
        pool.join()


def run_on_ray(
    address: str | None,
    pending: list[tuple[int, int, ModelEntry]],
    source_root: str,
    config: DecimateConfig,
    worker_fn: WorkerFn,
    on_result: Callable[[int, int, ModelResult], None],
    on_probe: Callable[[dict], None] = lambda versions: None,
    max_in_flight: int | None = None,
) -> None:
    import ray

    from .errors import DecimateError

    started_here = connect(address)
    try:
        remote = ray.remote(num_cpus=1, max_retries=MAX_RETRIES, retry_exceptions=False)(_task)
        try:
            on_probe(ray.get(ray.remote(num_cpus=1)(_probe).remote(config.worker_memory), timeout=600))
        except Exception as e:
            raise DecimateError(
                f"Ray workers cannot start Blender/pymeshlab ({type(e).__name__}: {e})"
            ) from e
        window = max_in_flight or max(1, 2 * int(ray.cluster_resources().get("CPU", 1)))

        def submit(item):
            return remote.remote(item[2], source_root, config, worker_fn)

        def wait_any(refs):
            return ray.wait(refs, num_returns=1)[0]

        for (k, pos, entry), ref in windowed(pending, window, submit, wait_any):
            try:
                result = ray.get(ref)
            except ray.exceptions.RayError as e:
                detail = f"the Ray task failed after {MAX_RETRIES} retries: {type(e).__name__}"
                result = ModelResult(entry.id, entry.category, entry.path, "crashed", detail)
            on_result(k, pos, result)
    finally:
        if started_here:
            ray.shutdown()


def connect(address: str | None) -> bool:
    """Join the Ray cluster at ``address`` unless this process already has; True if it joined.

    Raises :class:`~meshgpt_data.decimate.errors.DecimateError` with a one-line reason when Ray is
    missing or the cluster cannot be reached or refuses the driver's authentication.
    """
    from .errors import DecimateError

    try:
        import ray
    except ImportError as e:  # pragma: no cover - depends on the install
        raise DecimateError("--ray needs Ray: pip install 'meshgpt[ray]'") from e
    if ray.is_initialized():
        return False
    # Ray >= 2.52 knows token authentication (on by default from 2.61); older Ray has no
    # AuthenticationError, and the except clause then names a class nothing raises.
    auth_error = getattr(ray.exceptions, "AuthenticationError", _NeverRaised)
    try:
        ray.init(address=address, log_to_driver=False, configure_logging=False)
    except auth_error as e:
        raise DecimateError(token_help(address)) from e
    except (ConnectionError, RuntimeError, ValueError) as e:
        raise DecimateError(f"cannot connect to the Ray cluster at {address!r}: {e}") from e
    return True


def disconnect() -> None:
    import ray

    ray.shutdown()
