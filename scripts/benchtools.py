"""Measurement helpers shared by the benchmark scripts."""
import tracemalloc

import numpy as np

#: a growth exponent b of cost ~ N^b at most this is linear (timing noise allowed)
LINEAR_EXPONENT = 1.15


def peak_memory(fn) -> int:
    """Peak bytes allocated (tracemalloc; numpy reports its buffers) while fn runs."""
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        base = tracemalloc.get_traced_memory()[0]
        fn()
        return tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()


def growth(sizes, values) -> tuple[float, float]:
    """Exponents b of ``values ~ N^b``: fitted over every size (log-log least squares) and
    over the last step alone (the two largest sizes, where fixed overheads weigh least;
    a superlinear tail hides in the first). NaN with fewer than two sizes."""
    if len(sizes) < 2:
        return float("nan"), float("nan")
    ln, lv = np.log(np.asarray(sizes, float)), np.log(np.asarray(values, float))
    return float(np.polyfit(ln, lv, 1)[0]), float((lv[-1] - lv[-2]) / (ln[-1] - ln[-2]))


def growth_text(sizes, values) -> tuple[str, bool]:
    """('linear (N^0.98 overall, N^1.02 the last step)' or 'NOT linear (...)', linear):
    the verdict of the larger of the two exponents of :func:`growth`."""
    whole, last = growth(sizes, values)
    if not np.isfinite(whole):
        return "undetermined (one size)", True
    ok = max(whole, last) <= LINEAR_EXPONENT
    return (f"{'linear' if ok else 'NOT linear'} (N^{whole:.2f} overall, N^{last:.2f} the "
            f"last step)"), ok


def run_script(main) -> int:
    """``main()``'s exit status; a probcal error (a bad arm name, dataset or option value)
    is one line on stderr and exit 2, as on the probcal command line."""
    import sys
    from pathlib import Path

    from probcal.errors import ProbcalError
    try:
        return int(main() or 0)
    except ProbcalError as e:
        print(f"{Path(sys.argv[0]).name}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{Path(sys.argv[0]).name}: interrupted", file=sys.stderr)
        return 130
