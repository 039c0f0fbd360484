"""SDL-MVS network (paper Sections III-IV): feature pyramid, PSS, DHD, cost regularisation.

>>> model = load_model("default", device="cpu")
>>> out = model(images, intrinsics, cam_from_world, depth_min, depth_max)

See :class:`SDLMVS` for tensor shapes and conventions.
"""
from .config import SDLMVSConfig
from .dhd import DHD, clid_hypotheses, sid_hypotheses, uniform_hypotheses
from .network import SDLMVS
from .pss import PSS
from .weights import export_weights, load_model

__all__ = ["SDLMVS", "SDLMVSConfig", "PSS", "DHD", "clid_hypotheses", "sid_hypotheses",
           "uniform_hypotheses", "load_model", "export_weights"]
