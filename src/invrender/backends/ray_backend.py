"""Scale-out on Ray (the optional extra `pip install invrender[ray]`): a RendererBackend whose batches of views
are split over Ray workers, each holding its own renderer.

The solver's cost is its batches of perturbed views (12-18 renders per Jacobian), the multi-start search's its
hundreds of candidates. `RayBackend` sends the B poses of a call to W actors in W contiguous slices, each actor
renders its slice with its own copy of the renderer (built by the factory on the worker: a black-box renderer
such as Mitsuba holds state that does not travel), and the images come back in the order of the poses. A view's
image does not depend on the views rendered with it (common random numbers: the same seed for every view), so
the result equals a local run's. The workers join a running cluster (`address`: "auto", or "HOST:PORT" of its
head) or, with address=None, a Ray instance started in this process.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from ..scene.pose import Pose, Rotation
from .base import RendererBackend, split_poses


def import_ray():
    """The ray module; ValueError naming the extra to install when it is missing."""
    try:
        import ray
    except ImportError:
        raise ValueError("ray: the Ray scale-out needs the optional extra: pip install 'invrender[ray]'") from None
    return ray


def connect(address: str | None) -> None:
    """Join the Ray cluster at `address` ("auto": the one this machine runs; "HOST:PORT": its head) or, with None,
    start a Ray instance in this process; nothing if one is already joined. ValueError when none can be reached."""
    ray = import_ray()
    if ray.is_initialized():
        return
    try:
        ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise ValueError(f"ray: cannot join the Ray cluster at {address!r} ({type(exc).__name__}: {exc})") from None


class _Renderer:
    """The worker side: one renderer built by `factory`, rendering slices of poses (optionally under a sun)."""

    def __init__(self, factory: Callable[[], RendererBackend], threads: int):
        torch.set_num_threads(threads)
        self.backend = factory()

    def render(self, R: torch.Tensor, t: torch.Tensor, sun: torch.Tensor | None = None) -> torch.Tensor:
        backend = self.backend if sun is None else self.backend.with_sun(sun)
        return backend.render(Pose(Rotation("matrix", R), t))


class RayBackend:
    """A RendererBackend rendering each batch over `workers` Ray actors (module docstring).

    factory: () -> RendererBackend, called once on each worker and once here (for the image size, camera and
    scene the solver's checks read); it must be picklable (a function or a closure over picklable values).
    workers: actors (each one CPU of the cluster); threads: torch threads per actor; address: as in `connect`.
    """

    def __init__(self, factory: Callable[[], RendererBackend], workers: int = 2, threads: int = 1,
                 address: str | None = "auto"):
        if not callable(factory):
            raise ValueError(f"factory: expected a callable () -> RendererBackend, got {type(factory).__name__}")
        if not (isinstance(workers, int) and workers >= 1):
            raise ValueError(f"workers: expected an integer >= 1, got {workers!r}")
        if not (isinstance(threads, int) and threads >= 1):
            raise ValueError(f"threads: expected an integer >= 1, got {threads!r}")
        ray = import_ray()
        connect(address)
        self.local = factory()
        actor = ray.remote(num_cpus=1)(_Renderer)
        self._actors = [actor.remote(factory, threads) for _ in range(workers)]
        self._ray = ray

    @property
    def width(self) -> int:
        return self.local.width

    @property
    def height(self) -> int:
        return self.local.height

    def __getattr__(self, name: str):
        """The local renderer's other attributes (camera, object, scene, spp, ...), for the solver's checks."""
        if name.startswith("_") or name == "local":
            raise AttributeError(name)
        return getattr(self.local, name)

    def render(self, poses: Pose | Sequence[Pose], sun: torch.Tensor | None = None) -> torch.Tensor:
        """Images [B, H, W, C] of the poses, the B views split over the workers in contiguous slices."""
        views = split_poses(poses)
        R = torch.stack([R for R, _ in views])
        t = torch.stack([t for _, t in views])
        dtype = getattr(getattr(self.local, "object", None), "mesh", None)
        dtype = torch.float32 if dtype is None else dtype.vertices.dtype
        slices = [s for s in torch.arange(len(views)).tensor_split(len(self._actors)) if s.numel()]
        futures = [actor.render.remote(R[s].to(dtype), t[s].to(dtype), sun)
                   for actor, s in zip(self._actors, slices)]
        return torch.cat(self._ray.get(futures))

    def with_sun(self, direction: torch.Tensor) -> _SunView:
        """The renderer with the sun along `direction` [3] (see InvrenderBackend.with_sun), on the same workers."""
        if not callable(getattr(self.local, "with_sun", None)):
            raise ValueError(f"estimate_light: the {type(self.local).__name__} backend cannot move the light")
        return _SunView(self, direction.detach())

    def close(self) -> None:
        """End the workers."""
        for actor in self._actors:
            self._ray.kill(actor)
        self._actors = []


class _SunView:
    """RayBackend.with_sun: renders on the same workers under another sun."""

    def __init__(self, parent: RayBackend, sun: torch.Tensor):
        self.parent, self.sun = parent, sun

    @property
    def width(self) -> int:
        return self.parent.width

    @property
    def height(self) -> int:
        return self.parent.height

    def render(self, poses: Pose | Sequence[Pose]) -> torch.Tensor:
        return self.parent.render(poses, sun=self.sun)
