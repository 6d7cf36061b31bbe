"""probcal report RESULT [--dataset DATASET] --out report.html [--png DIR]"""
from __future__ import annotations

import sys
import time


def register(sub):
    p = sub.add_parser("report", help="an HTML report of a calibration result",
                       description="Write one self-contained HTML page (figures embedded, no "
                                   "network) about a calibration result folder: the "
                                   "chi-square test, the parameter table, residuals, "
                                   "identifiability, the correlation matrix and, for "
                                   "synthetic data, the errors against truth.")
    p.add_argument("result", help="result folder written by 'probcal calibrate'")
    p.add_argument("--dataset", help="the dataset folder that was calibrated: adds residuals "
                                     "before calibration and, if it has truth/, the errors "
                                     "against truth")
    p.add_argument("--out", required=True, help="HTML file to write (replaced atomically)")
    p.add_argument("--png", metavar="DIR", help="also write every figure as DIR/<name>.png")
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(func=run)


def run(args) -> int:
    from probcal.commands.args import note_inside_folders
    from probcal.dataset import check_figure_folder, check_output_file
    from probcal.report import write_report

    check_output_file(args.out)
    if args.png:
        check_figure_folder(args.png)
    t0 = time.perf_counter()

    def progress(message: str) -> None:
        if not args.quiet:
            print(f"probcal report: {message} ...", file=sys.stderr, flush=True)

    files = write_report(args.result, args.out, dataset_dir=args.dataset, png_dir=args.png,
                         progress=progress)
    if not args.quiet:
        size = files.html.stat().st_size / 1024
        print(f"wrote {files.html} ({size:.0f} KB, {len(files.figures)} figures: "
              f"{', '.join(files.figures)}) in {time.perf_counter() - t0:.1f} s")
        if files.pngs:
            print(f"wrote {len(files.pngs)} PNG files to {args.png}")
        for note in files.data.notes:                  # the page's notes, here too
            print(f"note: {note}", file=sys.stderr)
        note_inside_folders(args.out, *files.pngs[:1])
    return 0
