"""Synthetic aerial data: procedural 2.5D towns, an Open3D ray-cast renderer, and writers for
WHU-MVS / LuoJia-MVS datasets and for raw drone flights (EXIF GPS JPEGs + ground truth).

Conventions: town frame in local metres (x east, y north, z up); cameras ``cam_from_world``
4x4 with OpenCV axes; ``K`` pixel-centre (integer pixel index = pixel centre).
"""
from .cameras import aerial_camera, pinhole_K
from .flight import FlightOptions, flight_town, write_flight
from .render import RenderOptions, render_view
from .town import Town, TownOptions, make_town
from .whu_writer import WhuOptions, write_whu_dataset

__all__ = ["FlightOptions", "RenderOptions", "Town", "TownOptions", "WhuOptions", "aerial_camera",
           "flight_town", "make_town", "pinhole_K", "render_view", "write_flight", "write_whu_dataset"]
