"""Black-box renderers for the Jacobian pipeline, behind one interface (RendererBackend): Mitsuba 3 and an
external command. Mitsuba is imported only when its backend is used."""

from .base import RendererBackend, split_poses
from .external import ExternalCommandBackend, ExternalCommandError
from .mitsuba import MitsubaPoseBackend, MitsubaUnavailable, load_mitsuba, render_mitsuba, scene_dict

__all__ = ["ExternalCommandBackend", "ExternalCommandError", "MitsubaPoseBackend", "MitsubaUnavailable",
           "RendererBackend", "load_mitsuba", "render_mitsuba", "scene_dict", "split_poses"]
