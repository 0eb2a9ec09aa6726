"""The hint noise levels the guidance benches sweep (clean, N(0, 0.5 px) + 5 % outliers,
N(0, 1 px) + 10 %) and their `--noises` option, which picks some of them (`;`-separated: the
names hold commas)."""

NOISES = [("clean", 0.0, 0.0), ("N(0,0.5)+5%", 0.5, 0.05), ("N(0,1)+10%", 1.0, 0.10)]


def add_noises_argument(ap, what="hint noise levels"):
    """Adds `--noises` to the argparse parser `ap`; `what` begins its help (whose `%` are
    doubled: argparse formats help strings with `%`)."""
    names = "; ".join(n for n, _, _ in NOISES)
    ap.add_argument("--noises", help=f"{what}, ';'-separated (default: all), of: {names}"
                    .replace("%", "%%"))


def chosen_noises(ap, arg, always=()):
    """The `(name, sigma, outliers)` levels that `--noises` (`arg`) names, with those named in
    `always`, in the order of `NOISES`; all of them when it is unset. An unknown name is an
    error of `ap`."""
    if not arg:
        return list(NOISES)
    wanted = set(arg.split(";")) | set(always)
    unknown = wanted - {n for n, _, _ in NOISES}
    if unknown:
        ap.error(f"--noises: unknown level(s) {'; '.join(sorted(unknown))}")
    return [n for n in NOISES if n[0] in wanted]
