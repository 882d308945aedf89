"""`bubblebox-cal water-index`: refractive index of (sea)water for given conditions."""
from __future__ import annotations

from bubblebox_core.arg_types import finite_float, nonneg_float, number_in, positive_float

HELP = "refractive index of (sea)water from temperature, salinity, depth/pressure and wavelength"
DESCRIPTION = """Refractive index of (sea)water relative to air.

Quan & Fry (1995) at the surface plus the Millard & Seaver (1990) pressure terms; depth is converted to
sea pressure with UNESCO 1983 (Fofonoff & Millard). Valid for 0-30 degC, 0-40 PSU, 0-11000 dbar and
400-700 nm; outside that range the command refuses unless --extrapolate is given.

example:  bubblebox-cal water-index --temperature 3 --salinity 35 --depth 1500 --wavelength 550
"""


def add_arguments(p):
    p.add_argument("--temperature", type=finite_float, required=True, metavar="DEGC", help="temperature, degrees C")
    p.add_argument("--salinity", type=finite_float, default=0.0, metavar="PSU", help="practical salinity (default 0)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--depth", type=nonneg_float, metavar="M", help="depth below the surface, metres (default 0)")
    g.add_argument("--pressure", type=nonneg_float, metavar="DBAR", help="sea (gauge) pressure, decibar")
    p.add_argument("--wavelength", type=positive_float, default=550.0, metavar="NM",
                   help="vacuum wavelength, nanometres (default 550)")
    p.add_argument("--latitude", type=number_in(float, -90, 90), default=45.0, metavar="DEG",
                   help="latitude for the depth -> pressure conversion, degrees (default 45)")
    p.add_argument("--extrapolate", action="store_true",
                   help="allow conditions outside the equations' fitted range")


def run(args) -> int:
    from bubblebox_cal.geometry.water import (
        WaterConditions,
        WaterError,
        depth_from_pressure,
        pressure_term,
        quan_fry_index,
        seawater_index,
    )
    from bubblebox_core.cli import emit
    from bubblebox_core.errors import InputError

    try:
        lam = args.wavelength * 1e-9
        if args.pressure is not None:
            if args.pressure < 0:
                raise WaterError(f"--pressure must be >= 0 dbar (gauge), got {args.pressure}")
            p = args.pressure
            depth = depth_from_pressure(p, args.latitude)
            w = WaterConditions(args.temperature, args.salinity, depth, lam, args.latitude)
        else:
            w = WaterConditions(args.temperature, args.salinity, args.depth or 0.0, lam, args.latitude)
            p = w.sea_pressure_dbar
        n = seawater_index(w.temperature_c, w.salinity_psu, p, w.wavelength_m, extrapolate=args.extrapolate)
    except WaterError as e:
        msg = str(e).replace("water: ", "")
        for field, flag in (("temperature_c", "--temperature"), ("salinity_psu", "--salinity"),
                            ("depth_m", "--depth"), ("wavelength_m", "--wavelength"),
                            ("sea_pressure_dbar", "--pressure/--depth"), ("latitude_deg", "--latitude")):
            msg = msg.replace(field, flag)
        raise InputError(msg) from None
    doc = {
        "refractive_index": n,
        "relative_to": "air",
        "surface_index_quan_fry_1995": float(quan_fry_index(w.temperature_c, w.salinity_psu, lam)),
        "pressure_term_millard_seaver_1990": float(pressure_term(w.temperature_c, w.salinity_psu, p, lam)),
        "temperature_c": w.temperature_c,
        "salinity_psu": w.salinity_psu,
        "depth_m": w.depth_m,
        "sea_pressure_dbar": p,
        "wavelength_nm": args.wavelength,
        "latitude_deg": w.latitude_deg,
        "extrapolated": bool(args.extrapolate),
    }
    text = (f"n = {n:.6f} (relative to air) for {w.temperature_c:g} degC, {w.salinity_psu:g} PSU, "
            f"{w.depth_m:.1f} m ({p:.1f} dbar), {args.wavelength:g} nm\n"
            f"  surface (Quan & Fry 1995): {doc['surface_index_quan_fry_1995']:.6f}\n"
            f"  pressure term (Millard & Seaver 1990): {doc['pressure_term_millard_seaver_1990']:+.6f}")
    emit(args, doc, text)
    return 0
