"""Urban maps: building footprints with heights, validated, indexed and hashed.

``load_map(path)`` reads GeoJSON (local metres or WGS84) or CityJSON; ``load_default_map()``
the embedded Rotterdam Delfshaven district. See :mod:`gcs_bridge.urban.loader` for the file
conventions and :mod:`gcs_bridge.urban.model` for :class:`UrbanMap`.
"""

from .loader import (
    MapError,
    MapWarning,
    default_map_path,
    load_default_map,
    load_map,
    parse_geojson,
)
from .model import Building, EdgeIndex, UrbanMap

__all__ = [
    "Building",
    "EdgeIndex",
    "MapError",
    "MapWarning",
    "UrbanMap",
    "default_map_path",
    "load_default_map",
    "load_map",
    "parse_geojson",
]
