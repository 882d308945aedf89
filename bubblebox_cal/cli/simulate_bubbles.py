"""`bubblebox-cal simulate-bubbles`: a back-lit bubble stereo (or 3-camera) sequence with ground truth."""
from __future__ import annotations

from bubblebox_core.arg_types import nonneg_float, nonneg_int, number_in, positive_float

HELP = "render a simulated sequence of rising bubbles (images + ground truth) through a rig's cameras"
DESCRIPTION = """Ellipsoid bubbles rising on zig-zag paths in a few plumes, rendered through the rig's real
camera models (refraction included), back-lit. Writes a session (docs/session-format.md) and the ground truth
in DIR/ground_truth/bubbles.json (docs/bubble-simulator.md).

scenes:
  random        every bubble in view for the whole sequence (default; --bubbles, --frames, --fps, --plumes)
  paper-table1  Jordt et al. 2015 Table 1: 300 bubbles born below the view over 100 frames at 20 Hz in three
                plumes, mean volume 42.62 mm^3, mean rise 35.94 cm/s (options given explicitly still apply)

diameters (--diameter-mm, equivalent diameter in mm):
  MIN:MAX | uniform:MIN:MAX | normal:MEAN:SD | lognormal:MEDIAN:SIGMA (SIGMA of ln d, no unit)

examples:
  bubblebox-cal simulate-bubbles --rig bubblebox-flatport --bubbles 15 --frames 12 --out seq
  bubblebox-cal simulate-bubbles --scene paper-table1 --rig bubblebox-flatport-3cam --out table1
  bubblebox-cal simulate-bubbles --scene paper-table1 --exposure-s 0.004 --focus-m 0.2 --f-number 2.8 --out blur
"""

SCENES = ("random", "paper-table1")


def add_arguments(p):
    p.add_argument("--rig", default="bubblebox-flatport", help="rig preset or description file (.toml)")
    p.add_argument("--scene", default="random", choices=SCENES, help="scene (default random; see above)")
    p.add_argument("--bubbles", type=number_in(int, 0, 100000), default=None, help="number of bubbles (default 15; paper-table1: 300)")
    p.add_argument("--frames", type=number_in(int, 1, 100000), default=None, help="number of frames (default 12; paper-table1: 100)")
    p.add_argument("--fps", type=positive_float, default=None, help="frame rate, Hz (default 60; paper-table1: 20)")
    p.add_argument("--plumes", type=number_in(int, 1, 1000), default=None, help="number of plumes (default 3)")
    p.add_argument("--diameter-mm", default=None, metavar="SPEC",
                   help="equivalent-diameter distribution in mm (default 2:6; paper-table1: lognormal:4.19:0.15 scaled to "
                        "the paper's mean volume 42.62 mm^3)")
    p.add_argument("--cameras", default=None, metavar="LIST",
                   help="comma-separated cameras to render, e.g. cam0,cam1,cam2 (default: every camera of the rig)")
    p.add_argument("--noise", type=nonneg_float, default=1.0, help="read noise, 8-bit digital numbers (default 1)")
    p.add_argument("--supersample", type=number_in(int, 1, 16), default=2, help="s x s rays per pixel (default 2)")
    p.add_argument("--exposure-s", type=nonneg_float, default=0.0,
                   help="exposure time for motion blur, s (default 0: none)")
    p.add_argument("--blur-samples", type=number_in(int, 1, 1000), default=None,
                   help="sub-exposure renders for motion blur (default: bubbles move <= 0.5 px between them)")
    p.add_argument("--focus-m", type=positive_float, default=None,
                   help="defocus blur: distance from the camera in focus, m (with --aperture-mm or --f-number)")
    p.add_argument("--aperture-mm", type=positive_float, default=None, help="defocus blur: entrance pupil diameter, mm")
    p.add_argument("--f-number", type=positive_float, default=None,
                   help="defocus blur: f-number N (pupil = focal length / N, focal from --pixel-um)")
    p.add_argument("--pixel-um", type=positive_float, default=5.5, help="pixel pitch for --f-number, um (default 5.5)")
    p.add_argument("--shading", default="ring",
                   choices=("ring", "dark", "low-contrast", "physical", "physical-narrow"),
                   help="bubble appearance: ring (dark rim, bright core; default), dark (dark disc), low-contrast, "
                        "physical (Fresnel ray trace against a 20 deg back-light: bright core), physical-narrow "
                        "(4 deg, collimated: dark disc); see docs/bubble-simulator.md")
    p.add_argument("--backlight-deg", type=positive_float, default=None,
                   help="physical shading with this back-light angular radius, deg (0 < deg <= 90)")
    p.add_argument("--light-gradient", type=nonneg_float, default=0.0,
                   help="uneven back-light: relative change across the image (default 0)")
    p.add_argument("--vignetting", type=nonneg_float, default=0.0,
                   help="back-light drop at the image corners, relative (default 0)")
    p.add_argument("--particles", type=number_in(int, 0, 100000), default=0,
                   help="dark specks (suspended particles) per frame and camera (default 0)")
    p.add_argument("--no-ray-cache", action="store_true", help="back-project every ray every frame (slower)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="random seed (default 0)")
    p.add_argument("--out", required=True, help="session folder to create")
    p.add_argument("--overwrite", action="store_true", help="replace an existing session in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _defaults(args):
    table1 = args.scene == "paper-table1"
    from bubblebox_cal.simulation import bubbles as S

    d = {"bubbles": 300 if table1 else 15, "frames": 100 if table1 else 12,
         "fps": S.PAPER_TABLE1_FPS if table1 else 60.0, "plumes": 3,
         "diameter_mm": None if table1 else "2:6"}   # paper-table1: its own (matched to the paper's mean)
    for k, v in d.items():
        if getattr(args, k) is None:
            setattr(args, k, v)


def run(args) -> int:
    from bubblebox_cal.simulation import bubbles as S
    from bubblebox_cal.simulation import optics
    from bubblebox_cal.simulation.rig_file import load_rig
    from bubblebox_core.cli import emit
    from bubblebox_core.errors import InputError

    _defaults(args)
    if args.bubbles < 0 or args.frames < 1 or args.plumes < 1 or args.fps <= 0:
        raise InputError("--bubbles >= 0, --frames >= 1, --plumes >= 1 and --fps > 0 please")
    if not 1 <= args.supersample <= 8:
        raise InputError(f"--supersample {args.supersample}: use 1..8")
    if args.diameter_mm is None:
        diameter, kind = S.PAPER_TABLE1_DIAMETER, "lognormal"
    else:
        try:
            kind, a, b = S.parse_diameter_spec(args.diameter_mm, scale=1e-3, what="--diameter-mm")
        except S.DiameterSpecError as e:
            raise InputError(f"{e} (millimetres)") from None
        diameter = (a, b) if kind == "uniform" else f"{kind}:{a!r}:{b!r}"
    if args.exposure_s < 0 or args.exposure_s > 1.0:
        raise InputError(f"--exposure-s {args.exposure_s}: give 0 .. 1 s")
    if args.blur_samples is not None and not 1 <= args.blur_samples <= 256:
        raise InputError(f"--blur-samples {args.blur_samples}: use 1..256")
    vrig = load_rig(args.rig)
    rig = vrig.rig("water")
    if args.cameras:
        cams = tuple(c.strip() for c in args.cameras.split(",") if c.strip())
        bad = [c for c in cams if c not in vrig.names]
        if bad or not cams or len(set(cams)) != len(cams):
            raise InputError(f"--cameras {args.cameras!r}: give distinct cameras of {vrig.name} "
                             f"({', '.join(vrig.names)})")
    else:
        cams = tuple(vrig.names)
    aperture_m = None
    if args.focus_m is not None or args.aperture_mm is not None or args.f_number is not None:
        if args.focus_m is None or args.focus_m <= 0:
            raise InputError("--focus-m: defocus blur needs the focus distance (> 0 m) with --aperture-mm or "
                             "--f-number")
        if (args.aperture_mm is None) == (args.f_number is None):
            raise InputError("--aperture-mm / --f-number: give exactly one of them with --focus-m")
        if args.aperture_mm is not None:
            if not 0 <= args.aperture_mm <= 100:
                raise InputError(f"--aperture-mm {args.aperture_mm}: give 0 .. 100 mm")
            aperture_m = args.aperture_mm * 1e-3
        else:
            if not args.f_number > 0 or not args.pixel_um > 0:
                raise InputError(f"--f-number {args.f_number} / --pixel-um {args.pixel_um}: both must be > 0")
            aperture_m = optics.focal_px(rig.cameras[cams[0]].lens) * args.pixel_um * 1e-6 / args.f_number
    blur = S.Blur(exposure_s=args.exposure_s, samples=args.blur_samples, focus_m=args.focus_m,
                  aperture_m=aperture_m)
    if args.backlight_deg is not None:
        if not 0 < args.backlight_deg <= 90:
            raise InputError(f"--backlight-deg {args.backlight_deg}: give an angle in (0, 90] degrees")
        import math
        shading = S.Shading("physical", backlight_half_angle_rad=math.radians(args.backlight_deg))
    else:
        shading = args.shading
    illumination = (S.Illumination(gradient=args.light_gradient, vignetting=args.vignetting,
                                   particles=args.particles, seed=args.seed)
                    if (args.light_gradient or args.vignetting or args.particles) else None)
    if args.scene == "paper-table1" and args.plumes != 3:
        raise InputError("--plumes: the paper-table1 scene has its three plume sources; leave --plumes out")
    try:
        if args.scene == "paper-table1":
            bubbles = S.paper_table1_bubbles(args.seed, n=args.bubbles, frames=args.frames, fps=args.fps,
                                             diameter_m=diameter)
        else:
            bubbles = S.random_bubbles(args.bubbles, plumes=args.plumes, seed=args.seed, diameter_m=diameter,
                                       fps=args.fps, frames=args.frames)
    except S.DiameterSpecError as e:
        raise InputError(f"--diameter-mm: {e}") from None
    except InputError as e:
        raise InputError(f"--scene {args.scene}: {e}") from None
    bar = None
    if not args.no_progress and not args.json:
        from bubblebox_core.progress import progress_bar
        bar = progress_bar(args.frames, "rendering", "frame")
    try:
        options = S.SequenceOptions(frames=args.frames, fps=args.fps, cameras=cams, supersample=args.supersample,
                                    noise=args.noise, seed=args.seed, blur=blur, ray_cache=not args.no_ray_cache,
                                    rig_name=vrig.name, scene=args.scene,
                                    scene_meta={"diameter_spec_m": list(diameter) if kind == "uniform" else diameter,
                                                "plumes": args.plumes, "seed": args.seed},
                                    progress=(lambda f: bar.update(1)) if bar else None, overwrite=args.overwrite,
                                    shading=shading, illumination=illumination)
        truth = S.simulate_sequence(rig, args.out, bubbles, options)
    finally:
        if bar:
            bar.close()
    sm = truth["summary"]
    doc = {"session": str(args.out), "rig": vrig.name, "scene": args.scene, "cameras": list(cams),
           "bubbles": len(bubbles), "frames": args.frames, "fps": args.fps,
           "ground_truth": f"{args.out}/ground_truth/bubbles.json",
           "total_volume_m3": sum(b["volume_m3"] for b in truth["bubbles"]),
           "mean_volume_m3": sm.get("mean_volume_m3"), "mean_rise_speed_m_s": sm.get("mean_rise_speed_m_s"),
           "min_frames_visible_all": sm.get("min_frames_visible_all"), "overlaps": sm["overlaps"],
           "blur": blur.to_dict()}
    never = sum(1 for b in truth["bubbles"] if not b["frames_visible_all"])
    text = (f"{args.out}: {len(bubbles)} bubbles, {args.frames} frames at {args.fps:g} Hz, cameras "
            f"{','.join(cams)} ({vrig.name}); ground truth in {doc['ground_truth']}")
    if bubbles:
        text += (f"\n  mean volume {sm['mean_volume_m3'] * 1e9:.2f} mm^3, mean rise {sm['mean_rise_speed_m_s'] * 100:.2f}"
                 f" cm/s; every bubble fully visible in all cameras for >= {sm['min_frames_visible_all']} frames"
                 + (f" ({never} never)" if never else ""))
    emit(args, doc, text)
    return 0
