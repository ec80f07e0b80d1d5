"""``relay-gcs feasible``: the communication-feasible area and desired orbit at a convoy
position, printed (or as JSON) and drawn (top view: buildings by height, the cross-section
at the orbit height, the orbit).

Examples::

    relay-gcs feasible --at 530 330                 # default map, picture feasible_530_330.png
    relay-gcs feasible --map city.geojson --at 120 45 --json --out orbit.png
    relay-gcs feasible --latlon 51.9062 4.4540 --centre inscribed --no-picture
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from companion.params import Params, ParamsError, load_default_params, load_params
from gcs_bridge.feasible import FeasibleArea, n_sections
from gcs_bridge.orbit import DesiredOrbit, desired_orbit
from gcs_bridge.urban import MapError, MapWarning, UrbanMap, default_map_path, load_map


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--map", default=None, metavar="FILE",
                   help=f"GeoJSON/CityJSON map (default: the embedded {default_map_path().name})")
    pos = p.add_mutually_exclusive_group(required=True)
    pos.add_argument("--at", nargs=2, type=float, metavar=("X", "Y"),
                     help="convoy position, local metres east/north of the map origin")
    pos.add_argument("--latlon", nargs=2, type=float, metavar=("LAT", "LON"),
                     help="convoy position in WGS84 degrees (the map must state its origin)")
    p.add_argument("--params", default=None, help="TOML parameters (default params/default.toml)")
    p.add_argument("--centre", choices=["mean", "inscribed"], default=None,
                   help="orbit centre rule (default: params orbit.centre)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--out", default=None, metavar="PNG",
                   help="picture file (default feasible_X_Y.png in the current folder)")
    p.add_argument("--no-picture", action="store_true", help="do not draw a picture")


def run(args: argparse.Namespace) -> int:
    try:
        params = load_params(args.params) if args.params else load_default_params()
    except ParamsError as exc:
        print(f"relay-gcs feasible: {exc}", file=sys.stderr)
        return 2
    if args.centre:
        params = dataclasses.replace(params, orbit=dataclasses.replace(params.orbit, centre=args.centre))
    path = Path(args.map) if args.map else default_map_path()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", MapWarning)
            umap = load_map(path)
    except MapError as exc:
        print(f"relay-gcs feasible: {exc}", file=sys.stderr)
        return 2
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    xy = _position(args, umap)
    if xy is None:
        return 2
    orbit = desired_orbit(umap, xy, params)
    other = "inscribed" if params.orbit.centre == "mean" else "mean"
    alt = desired_orbit(umap, xy, dataclasses.replace(
        params, orbit=dataclasses.replace(params.orbit, centre=other)))
    picture = None
    if not args.no_picture:
        picture = Path(args.out) if args.out else Path(f"feasible_{xy[0]:.0f}_{xy[1]:.0f}.png")
        try:
            draw(umap, xy, params, orbit, picture)
        except OSError as exc:
            print(f"relay-gcs feasible: cannot write picture {picture} ({exc})", file=sys.stderr)
            return 2
    result = _result(umap, path, xy, params, orbit, alt, other, picture)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        _print_text(result)
    return 0 if orbit.ok else 1


def _position(args: argparse.Namespace, umap: UrbanMap) -> tuple[float, float] | None:
    if args.latlon is not None:
        if umap.origin is None:
            print("relay-gcs feasible: --latlon needs a map that states its WGS84 origin; use --at X Y",
                  file=sys.stderr)
            return None
        enu = umap.origin.to_enu(args.latlon[0], args.latlon[1], umap.origin.alt_m)
        xy = (float(enu[0]), float(enu[1]))
    else:
        xy = (float(args.at[0]), float(args.at[1]))
    if not all(math.isfinite(v) for v in xy):
        print("relay-gcs feasible: the position is not finite", file=sys.stderr)
        return None
    return xy


def _result(umap: UrbanMap, path: Path, xy: tuple[float, float], params: Params, o: DesiredOrbit,
            alt: DesiredOrbit, other: str, picture: Path | None) -> dict[str, Any]:
    res: dict[str, Any] = {
        "map": str(path), "map_hash": umap.map_hash, "params": params.source,
        "convoy_xy_m": list(xy), "ok": o.ok, "reason": o.reason,
        "centre": params.orbit.centre,
        "centre_x_m": _num(o.centre_x_m), "centre_y_m": _num(o.centre_y_m),
        "height_m": _num(o.height_m), "radius_m": _num(o.radius_m),
        "tallest_building_m": _num(o.tallest_building_m),
        "azimuth_step_deg": params.feasible.azimuth_step_deg,
        "n_sections": n_sections(params.feasible.azimuth_step_deg),
        "r_com_max_m": params.feasible.r_com_max_m,
        f"height_with_{other}_centre_m": _num(alt.height_m),
        "picture": str(picture) if picture else None,
    }
    if o.ok and umap.origin is not None:
        lat, lon, _ = umap.origin.to_geodetic(np.array([o.centre_x_m, o.centre_y_m, o.height_m]))
        res["centre_lat_deg"] = round(float(lat), 7)
        res["centre_lon_deg"] = round(float(lon), 7)
    return res


def _num(v: float) -> float | None:
    return round(float(v), 3) if math.isfinite(v) else None


def _print_text(r: dict[str, Any]) -> None:
    x, y = r["convoy_xy_m"]
    print(f"convoy at ({x:.1f}, {y:.1f}) m on {r['map']} (hash {r['map_hash'][:12]})")
    if not r["ok"]:
        print(f"no orbit: {r['reason']}")
    else:
        print(f"orbit: centre ({r['centre_x_m']:.1f}, {r['centre_y_m']:.1f}) m, height "
              f"{r['height_m']:.1f} m, radius {r['radius_m']:.1f} m  [{r['centre']} centre]")
        if "centre_lat_deg" in r:
            print(f"       centre lat {r['centre_lat_deg']:.7f}, lon {r['centre_lon_deg']:.7f}")
        print(f"tallest building within {r['r_com_max_m']:.0f} m: {r['tallest_building_m']:.1f} m")
    alt = next(k for k in r if k.startswith("height_with_"))
    if r[alt] is not None:
        print(f"with the {alt.split('_')[2]} centre the orbit height would be {r[alt]:.1f} m")
    if r["picture"]:
        print(f"picture: {r['picture']}")


def draw(umap: UrbanMap, xy: tuple[float, float], params: Params, o: DesiredOrbit, out: Path) -> None:
    """Top view (buildings by height, range, cross-section at h_d, orbit) and the vertical
    section from the convoy through the orbit centre (the paper's Fig. 3a)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, av) = plt.subplots(1, 2, figsize=(14, 7), dpi=100, gridspec_kw={"width_ratios": [1.1, 1]})
    area = FeasibleArea.build(umap, xy, params, mode="sector")
    _top_view(fig, ax, umap, xy, params, o, area)
    _side_view(av, umap, xy, params, o, area)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def _top_view(fig: Any, ax: Any, umap: UrbanMap, xy: tuple[float, float], params: Params,
              o: DesiredOrbit, area: FeasibleArea) -> None:
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle
    from matplotlib.patches import Polygon as MplPolygon

    r = params.feasible.r_com_max_m
    patches, heights = [], []
    x0, y0, x1, y1 = xy[0] - r - 20, xy[1] - r - 20, xy[0] + r + 20, xy[1] + r + 20
    for b in umap.buildings:
        bx0, by0, bx1, by1 = b.polygon.bounds
        if bx1 < x0 or bx0 > x1 or by1 < y0 or by0 > y1:
            continue
        patches.append(MplPolygon(np.asarray(b.polygon.exterior.coords), closed=True))
        heights.append(b.height_m)
    pc = PatchCollection(patches, cmap="Greys", edgecolor="0.3", linewidth=0.3)
    pc.set_array(np.asarray(heights))
    pc.set_clim(0, max(umap.max_height_m, 1.0))
    ax.add_collection(pc)
    fig.colorbar(pc, ax=ax, shrink=0.7, label="building height (m)")
    ax.add_patch(Circle(xy, r, fill=False, ls=":", color="tab:blue", lw=0.8, label=f"range {r:.0f} m"))
    if o.ok:
        v = area.cross_section_vertices(o.height_m)
        ax.add_patch(MplPolygon(v, closed=True, facecolor="tab:green", alpha=0.25, edgecolor="tab:green",
                                lw=0.8, label=f"feasible cross-section at h_d = {o.height_m:.1f} m"))
        ax.add_patch(Circle((o.centre_x_m, o.centre_y_m), o.radius_m, fill=False, color="tab:red", lw=2,
                            label=f"orbit r = {o.radius_m:.0f} m"))
        ax.plot(o.centre_x_m, o.centre_y_m, "+", color="tab:red", ms=10)
        ax.plot([xy[0], o.centre_x_m], [xy[1], o.centre_y_m], "--", color="tab:purple", lw=0.8)
        title = f"orbit at {o.height_m:.1f} m, centre ({o.centre_x_m:.0f}, {o.centre_y_m:.0f}) [{params.orbit.centre}]"
    else:
        title = f"no orbit: {o.reason}"
    ax.plot(*xy, "^", color="tab:orange", ms=9, label="convoy")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper right", fontsize=8)


def _side_view(av: Any, umap: UrbanMap, xy: tuple[float, float], params: Params, o: DesiredOrbit,
               area: FeasibleArea) -> None:
    from shapely.geometry import LineString

    dx, dy = (o.centre_x_m - xy[0], o.centre_y_m - xy[1]) if o.ok else (1.0, 0.0)
    az = math.atan2(dy, dx) if math.hypot(dx, dy) > 0.5 else 0.0
    s, floor, ceil = area.vertical_section(az)
    r = params.feasible.r_com_max_m
    av.fill_between(s, np.minimum(floor, ceil), ceil, where=floor <= ceil, color="tab:green", alpha=0.25,
                    label="feasible (this section)")
    ray = LineString([xy, (xy[0] + r * math.cos(az), xy[1] + r * math.sin(az))])
    for i in umap.tree.query(ray, predicate="intersects"):
        b = umap.buildings[int(i)]
        inter = b.polygon.intersection(ray)
        for g in getattr(inter, "geoms", [inter]):
            c = np.asarray(g.coords) if hasattr(g, "coords") and not g.is_empty else np.empty((0, 2))
            if len(c) >= 2:
                d = np.hypot(c[:, 0] - xy[0], c[:, 1] - xy[1])
                av.bar(d.min(), b.height_m, width=max(d.max() - d.min(), 0.3), align="edge", color="0.45")
    av.plot([0], [params.feasible.convoy_antenna_height_m], "^", color="tab:orange", ms=9, label="convoy antenna")
    if o.ok:
        dc = math.hypot(dx, dy)
        av.hlines(o.height_m, max(dc - o.radius_m, 0.0), dc + o.radius_m, color="tab:red", lw=3,
                  label=f"orbit (h_d {o.height_m:.1f} m)")
        av.axhline(o.tallest_building_m + params.orbit.eps2_m, color="tab:red", ls=":", lw=0.8,
                   label="tallest building in range + eps2")
    top = max(o.height_m * 1.6 if o.ok else 0.0, umap.max_height_m * 2.5, 80.0)
    av.set_xlim(0, r)
    av.set_ylim(0, min(top, r))
    av.set_xlabel(f"distance from the convoy along azimuth {math.degrees(az):.1f} deg (m)")
    av.set_ylabel("height above the street (m)")
    av.set_title("vertical section through the convoy and the orbit centre", fontsize=10)
    av.legend(loc="upper right", fontsize=8)
