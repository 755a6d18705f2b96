"""``mtled``: demo, run, sweep, verify, bench, warp, view (docs/formats.md, Command line).

Exit status: 0 done; 1 the simulation failed; 2 bad input or usage (one ``error:`` line on stderr).
"""
from __future__ import annotations

import argparse
import os
import signal
import sys
import traceback
from importlib import resources

from fuzzy_mtled.preprocessing import InputError
from fuzzy_mtled.taichi_kernels.relax import SolveFailed

from . import outputs
from .case import load_case
from .outputs import OutputError
from .results import VERSION

DEMO_CASE = "demo.toml"
DEMO_3D_CASE = "demo3d.toml"
DEMO_STAGES = {False: "demo_stages.toml", True: "demo3d_stages.toml"}  # the demos in stages (--stages)


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(2)


def demo_case_path(three_d: bool = False, stages: bool = False) -> str:
    name = DEMO_STAGES[three_d] if stages else DEMO_3D_CASE if three_d else DEMO_CASE
    return str(resources.files("fuzzy_mtled.app") / "data" / name)


def _summary(s, out, case=None):
    cls = s.model.classification
    if cls is not None and hasattr(cls, "report_text"):
        print("classes:\n" + cls.report_text(f"mm^{s.model.dim}"))
    print(
        f"nodes {s.nodes}, integration points {s.integration_points}, steps {s.steps}, "
        f"converged {s.converged}, peak displacement {s.peak_displacement_mm:.3f} mm, "
        f"wall time {s.wall_s:.2f} s (preprocessing and compiling {s.preprocess_s:.2f} s, solve {s.solve_s:.2f} s)"
    )
    if out:
        from .run import OUTPUTS, outputs_of

        names = outputs_of(case) if case is not None else OUTPUTS
        print(f"wrote {out}: " + ", ".join(n for n in names if os.path.exists(os.path.join(out, n))))


def cmd_run(args, case_path, default_out):
    from .run import run_case

    case, text = load_case(case_path, args.set or [])
    out = args.out or default_out
    connect = args.connect
    if args.viewer:
        connect = _spawn_viewer()
    elif connect:
        _check_listening(connect)
    s = run_case(case, text, out, progress=not args.quiet, connect=connect)
    _summary(s, out, case)
    return 0


def cmd_serve(args):
    from .api import open_case
    from .recording import Recorder
    from .serve import serve

    if not 0 < args.port < 65536:
        raise InputError(f"--port {args.port}: a TCP port is 1 to 65535")
    opened = open_case(args.case, args.set or [])
    rec = None
    if args.record:
        model = opened.prepared.model
        rec = Recorder(args.record, model.dim, classes=model.classification.names, tolerance=opened.case["solver"]["tolerance"])
        rec.start(opened.image.data, model.classification)
    try:
        serve(opened, args.port, rec, ready=lambda: print(f"ready on 127.0.0.1:{args.port}", flush=True))
    except OSError as exc:
        raise InputError(f"--port {args.port}: cannot listen ({exc.strerror or exc})") from None
    finally:
        if rec is not None:
            rec.close()
    return 0


VIEWER_URL = "rerun+http://127.0.0.1:9876/proxy"  # where a rerun viewer started with its defaults listens


def _spawn_viewer() -> str:
    """Start a native rerun viewer (detached; it stays open after the run) and return the URL to stream to."""
    import subprocess

    _need_display("mtled view FILE --web after the run, or --connect a viewer elsewhere")
    subprocess.Popen(_rerun_cli() + ["--port", "9876"], start_new_session=True,
                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return VIEWER_URL


def _rerun_cli() -> list:
    """The command that starts rerun's own program: its binary itself, so that stopping it stops the server (the
    `python -m rerun` wrapper would leave the binary running when it is terminated)."""
    try:
        import rerun_cli

        exe = os.path.join(os.path.dirname(rerun_cli.__file__), "rerun.exe" if sys.platform == "win32" else "rerun")
        if os.path.exists(exe):
            return [exe]
    except ImportError:
        pass
    return [sys.executable, "-m", "rerun"]


def _check_listening(url: str) -> None:
    """InputError unless something listens at the viewer URL (rerun+http://HOST:PORT/proxy): refused before any
    work, rather than the run failing when its recording cannot reach the viewer."""
    import socket
    from urllib.parse import urlsplit

    try:
        parts = urlsplit(url.replace("rerun+http", "http", 1).replace("rerun+https", "https", 1))
        host, port = parts.hostname, parts.port or (443 if parts.scheme == "https" else 80)
    except ValueError:
        host = port = None
    if not host or not url.startswith(("rerun+http://", "rerun+https://")):
        raise InputError(f"--connect {url}: expected a viewer URL like {VIEWER_URL}")
    try:
        socket.create_connection((host, port), timeout=3).close()
    except OSError as exc:
        raise InputError(f"--connect {url}: no viewer listening at {host}:{port} ({exc.strerror or exc}); start one "
                         f"with `{sys.executable} -m rerun` or use --viewer") from None


def _need_display(instead: str) -> None:
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise InputError(f"no display to open the viewer on; {instead}")


def cmd_sweep(args):
    from .sweep import SweepFailed, run_sweep

    out = args.out or os.path.join("out", os.path.splitext(os.path.basename(args.case))[0] + "-sweep")
    try:
        run_sweep(args.case, args.vary or (), out, overrides=args.set or [], progress=not args.quiet, sample=args.sample or (),
                  samples=args.samples, seed=args.seed, workers=args.workers, scheduler=args.scheduler)
    except SweepFailed as exc:
        if args.debug:
            traceback.print_exc()
        print(f"error: sweep: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:  # the cluster is shut down by then; the runs that finished keep their folders
        print(f"error: interrupted; the runs complete in {out} are kept, and the same command resumes the sweep", file=sys.stderr)
        return 128 + (signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT)
    return 0


def cmd_verify(args):
    from importlib.util import find_spec

    for module in ("skfem", "matplotlib") + (("meshpy", "pyamg") if args.three_d else ()):
        if find_spec(module) is None:
            raise InputError(f"mtled verify needs the 'verify' extra ({module} is missing): pip install 'fuzzy-mtled[verify]'")
    if args.three_d:
        return _verify_3d(args)
    if args.resection:
        raise InputError("--resection is a --3d option (the 2D resection against FE is tests/test_stages.py)")
    from .verification import run_verify
    from .verification.cases import CASES

    specs = CASES
    if args.case:
        names = {c.name: c for c in CASES}
        bad = [n for n in args.case if n not in names]
        if bad:
            raise InputError(f"--case {bad[0]!r}: choose from {', '.join(names)}")
        specs = tuple(names[n] for n in args.case)
    if not args.h_max > 0:
        raise InputError(f"--h-max {args.h_max}: must be > 0 mm")
    if args.fe_levels < 1:
        raise InputError(f"--fe-levels {args.fe_levels}: must be >= 1")
    overrides = args.set or []
    if overrides:
        if not args.no_studies:
            raise InputError("--set needs --no-studies (the studies vary the default discretisation)")
        import tempfile

        from .case import load_case
        from .verification import prepare_case

        with tempfile.TemporaryDirectory() as tmp:  # bad keys or values fail here, before anything is written
            load_case(prepare_case(specs[0], tmp)[1], overrides)  # an error names the override
    out = args.out or os.path.join("out", "verify")
    with outputs.OutputFolder(out, ()).claim():  # one run of mtled per folder at a time; checked before any work
        run_verify(out, specs, h_max=args.h_max, max_levels=args.fe_levels, studies=not args.no_studies, overrides=overrides)
    studies = "" if args.no_studies else " studies.csv,"
    print(f"wrote {os.path.join(out, 'verify.md')}, table1.csv, table2.csv, budget.csv,{studies} figure9.png, figure10.png and recording.rrd")
    return 0


def _verify_3d(args):
    """``mtled verify --3d``: the 3D phantom against quadratic tetrahedra (app/verification/volume.py)."""
    if args.case:
        raise InputError("--case chooses a 2D case; --3d has one phantom")
    overrides = args.set or []
    if overrides:
        import tempfile

        from .case import load_case
        from .verification.volume import prepare

        with tempfile.TemporaryDirectory() as tmp:  # bad keys or values fail here, before anything is written
            load_case(prepare(tmp)[1], overrides)
    out = args.out or os.path.join("out", "verify3d")
    with outputs.OutputFolder(out, ()).claim():
        from .verification.volume import run_verify_3d

        run_verify_3d(out, overrides=overrides, breakdown=not args.no_studies, resection=args.resection)
    print(f"wrote {os.path.join(out, 'verify3d.md')} and table2_3d.csv")
    return 0


def cmd_warp(args):
    from .warp import warp_image_file, warp_points_file

    if (args.image is None) == (args.points is None):
        raise InputError("warp: give an IMAGE or --points POINTS.csv (one of them)")
    if args.points is not None:
        n = warp_points_file(args.run_dir, args.points, args.out, stage=args.stage)
        print(f"moved {n} points: wrote {args.out}")
    else:
        warp_image_file(args.run_dir, args.image, args.out, labels=args.labels, stage=args.stage)
        print(f"wrote {args.out}")
    return 0


def cmd_view(args):
    if not os.path.exists(args.file):
        raise InputError(f"{args.file}: no such recording")
    import subprocess

    if args.web:
        from urllib.parse import quote

        grpc = args.port + 1
        url = f"http://127.0.0.1:{args.port}/?url=" + quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
        print(f"serving {args.file} to a browser at {url} (Ctrl-C to stop)", flush=True)
        env = dict(os.environ, RUST_LOG=os.environ.get("RUST_LOG", "warn"))
        server = subprocess.Popen(_rerun_cli() + ["--serve-web", args.file, "--bind", "127.0.0.1",
                                                  "--web-viewer-port", str(args.port), "--port", str(grpc)], env=env)
        try:
            return server.wait()
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM is how serving ends: stop the server too, wherever it came from
            server.terminate()
            try:
                server.wait(timeout=10)
            except subprocess.TimeoutExpired:
                server.kill()
            return 0
    _need_display(f"serve the recording to a browser instead: mtled view {args.file} --web")
    return subprocess.call(_rerun_cli() + [args.file])


def build_parser():
    p = _Parser(prog="mtled", description="Fuzzy mesh-free TLED brain-shift simulation (no segmentation, no meshing).")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    p.add_argument("--version", action="version", version=f"mtled {VERSION}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    SET = dict(action="append", metavar="SECTION.KEY=VALUE",
               help="override a case-file key, VALUE in TOML syntax (e.g. materials.tumour.E=6000, "
                    "solver.tolerance=0.005, 'classes.names=[\"a\", \"b\"]'); repeatable; see docs/case-file.md")
    QUIET = dict(action="store_true", help="no progress on stderr")

    def run_options(parser):
        """What demo and run share: --set, --quiet, and live streaming to a viewer."""
        parser.add_argument("--set", **SET)
        parser.add_argument("--quiet", **QUIET)
        g = parser.add_mutually_exclusive_group()
        g.add_argument("--viewer", action="store_true", help="open a rerun viewer and stream the run to it while it solves")
        g.add_argument("--connect", nargs="?", const=VIEWER_URL, metavar="URL",
                       help=f"stream the run while it solves to a running viewer or gRPC proxy (default {VIEWER_URL}); "
                            "the recording file is written as well")
    d = sub.add_parser("demo", help="the embedded default case (MNI slice with a tumour)",
                       description="Run the embedded case (app/data/demo.toml): an axial MNI slice with a synthetic tumour.")
    d.add_argument("--3d", dest="three_d", action="store_true",
                   help="the 3D case instead: the MNI152 volume at 2 mm (app/data/demo3d.toml; about 90 s on 2 cores)")
    d.add_argument("--stages", action="store_true",
                   help="in stages: the craniotomy, then the tumour resected (app/data/demo_stages.toml, demo3d_stages.toml)")
    d.add_argument("--out", metavar="DIR", help="output folder (default out/demo, with --3d out/demo3d; --stages adds -stages)")
    run_options(d)
    r = sub.add_parser("run", help="one simulation",
                       description="One simulation: DIR/result.h5, recording.rrd and model.vtu (NIfTI-like inputs: also "
                                   "displacement.nii.gz, warped.nii.gz and transform_itk.nii.gz).")
    r.add_argument("case", metavar="CASE.toml", help="the case file (docs/case-file.md)")
    r.add_argument("--out", metavar="DIR", help="output folder (default out/<case name>); one run at a time")
    run_options(r)
    s = sub.add_parser("sweep", help="a parameter study: a grid (--vary) or Monte Carlo draws (--sample), on Dask if asked",
                       description="A parameter study. Each run writes DIR/<run-id>/ (result.h5, model.vtu, NIfTI for "
                                   "NIfTI inputs); the sweep writes DIR/sweep.csv (one row per run, with its status), "
                                   "DIR/summary.h5 (per-voxel mean and std across the converged runs) and one recording. "
                                   "Runs already complete in DIR are not run again. Exit 1 if any run failed (the others "
                                   "complete).")
    s.add_argument("case", metavar="CASE.toml", help="the case file")
    s.add_argument("--vary", action="append", metavar="SECTION.KEY=V1,V2,...",
                   help="values of one key (e.g. materials.tumour.E=3000,6000,12000); repeatable: every combination runs")
    s.add_argument("--sample", action="append", metavar="SECTION.KEY=DIST",
                   help="draw the key from DIST: uniform:a:b, normal:mean:sd or lognormal:median:sigma (sigma of the "
                        "natural log), e.g. materials.tumour.E=lognormal:6000:0.3; repeatable (one draw of each per run)")
    s.add_argument("--samples", type=int, metavar="N", help="how many Monte Carlo runs (with --sample)")
    s.add_argument("--seed", type=int, default=0, metavar="S", help="the draws' random seed (default 0): the same seed, the same runs")
    where = s.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, metavar="N",
                       help="run on a local Dask cluster of N worker processes, the cores shared out among them "
                            "(default: one run after the other in this process)")
    where.add_argument("--scheduler", metavar="ADDR",
                       help="run on an existing Dask cluster, e.g. tcp://10.0.0.5:8786 (its workers need fuzzy-mtled "
                            "and the case's files at the same paths; start them with --nthreads 1)")
    s.add_argument("--set", **SET)
    s.add_argument("--out", metavar="DIR", help="output folder (default out/<case name>-sweep)")
    s.add_argument("--quiet", **QUIET)
    v = sub.add_parser("verify", help="fuzzy mesh-free model against a finite-element model")
    v.add_argument("--out", help="output directory (default out/verify; out/verify3d with --3d)")
    v.add_argument("--3d", dest="three_d", action="store_true",
                   help="a 3D phantom against quadratic tetrahedra of its true surfaces (--no-studies: no breakdown)")
    v.add_argument("--resection", action="store_true",
                   help="with --3d: also the phantom with its tumour resected, against FE without it (about 45 min more)")
    v.add_argument("--case", action="append", help="run only this case (case1 ... case4); repeatable")
    v.add_argument("--h-max", type=float, default=16.0, help="largest interior FE edge of the coarsest mesh [mm] (default 16)")
    v.add_argument("--fe-levels", type=int, default=3, help="most FE meshes, halving h each time (default 3)")
    v.add_argument("--no-studies", action="store_true", help="skip the mesh-free convergence and materials studies")
    v.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override the mesh-free cases, e.g. discretisation.node_spacing=1.2 (needs --no-studies)")
    b = sub.add_parser("bench", help="performance report: DIR/bench.json and a summary table")
    b.add_argument("--out", help="output directory (default out/bench)")
    b.add_argument("--arch", choices=["cpu", "gpu"], default="cpu")
    b.add_argument("--precision", choices=["f32", "f64"], default="f64")
    b.add_argument("--no-scaling", action="store_true", help="skip the step-time scaling study")
    b.add_argument("--stages", action="store_true", help="also the demos in stages: each stage's build and solve")
    wp = sub.add_parser("warp", help="apply a run's predicted deformation to an image or to points",
                        description="Carry preoperative data into the predicted intraoperative configuration: an image "
                                    "(NIfTI, any grid in the preoperative space) or points (CSV x,y[,z] in mm).")
    wp.add_argument("run_dir", metavar="RUN_DIR", help="a run's output folder (its result.h5)")
    wp.add_argument("image", metavar="IMAGE", nargs="?", help="a NIfTI image in the preoperative space")
    wp.add_argument("--points", metavar="POINTS.csv", help="landmarks or tract points instead of an image (header x,y[,z], mm)")
    wp.add_argument("--out", required=True, metavar="OUT", help="the warped image (.nii.gz) or the moved points (.csv)")
    wp.add_argument("--labels", action="store_true", help="a label map: nearest-neighbour, the label values kept")
    wp.add_argument("--stage", metavar="NAME", help="a staged run's stage (default: the last)")
    sv = sub.add_parser("serve", help="the operating-room loop: answer OpenIGTLink updates of surface points",
                        description="Build the model once, print 'ready', then answer each update over OpenIGTLink "
                                    "on 127.0.0.1 (docs/api.md: POINT or POLYDATA 'preop' and 'intraop' in; IMAGE "
                                    "'displacement' and 'warped' and STRING 'status' out). Ctrl-C ends it.")
    sv.add_argument("case", metavar="CASE.toml", help="the case file (docs/case-file.md)")
    sv.add_argument("--port", type=int, default=18944, help="TCP port (default 18944, OpenIGTLink's)")
    sv.add_argument("--record", metavar="FILE.rrd", help="log every update to this recording, on the timeline 'update'")
    sv.add_argument("--set", **SET)
    w = sub.add_parser("view", help="open the rerun viewer on a recording (--web: in a browser)")
    w.add_argument("file", metavar="FILE.rrd", help="a recording (recording.rrd of a run, a sweep or verify)")
    w.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 and print its address")
    w.add_argument("--port", type=int, default=9090, metavar="PORT",
                   help="the web viewer's HTTP port with --web (default 9090; the data goes over PORT + 1)")
    return p


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so the same clean-up as Ctrl-C runs."""


def _on_term(signum, frame):
    raise Terminated


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, _on_term)
    try:
        if args.command == "demo":
            out = ("demo3d" if args.three_d else "demo") + ("-stages" if args.stages else "")
            return cmd_run(args, demo_case_path(args.three_d, args.stages), os.path.join("out", out))
        if args.command == "run":
            return cmd_run(args, args.case, os.path.join("out", os.path.splitext(os.path.basename(args.case))[0]))
        if args.command == "sweep":
            return cmd_sweep(args)
        if args.command == "view":
            return cmd_view(args)
        if args.command == "serve":
            return cmd_serve(args)
        if args.command == "warp":
            return cmd_warp(args)
        if args.command == "bench":
            from .bench import SCALING_SPACINGS, STAGE_CASES, run_bench

            run_bench(args.out or os.path.join("out", "bench"), args.arch, args.precision, () if args.no_scaling else SCALING_SPACINGS,
                      stage_cases=STAGE_CASES if args.stages else ())
            return 0
        if args.command == "verify":
            return cmd_verify(args)
    except InputError as exc:
        if args.debug:
            traceback.print_exc()
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except SolveFailed as exc:
        if args.debug:
            traceback.print_exc()
        print(f"error: simulation failed: {exc}", file=sys.stderr)
        return 1
    except OutputError as exc:
        if args.debug:
            traceback.print_exc()
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except RuntimeError as exc:
        if type(exc).__name__ != "FEFailed":  # app.verification.fe.FEFailed, not imported: verify is an extra
            raise
        if args.debug:
            traceback.print_exc()
        print(f"error: verification failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:
        # the recording is flushed and closed by run_case; result files only ever appear complete
        what = "interrupted after its results were written" if outputs.PUBLISHED else "interrupted; no result written"
        print(f"error: {what}", file=sys.stderr)
        return 128 + (signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT)
    return 0


if __name__ == "__main__":
    sys.exit(main())
