"""Greyscale PFM files for the benchmark scripts, in plain Python (no numpy): values in the
file's order, rows bottom to top, as the format stores them."""
import struct


def read_pfm(path):
    """(width, height, values) of a greyscale PFM, either byte order."""
    with open(path, "rb") as f:
        kind = f.readline().strip()
        assert kind == b"Pf", f"{path}: not a greyscale PFM"
        w, h = map(int, f.readline().split())
        scale = float(f.readline())
        fmt = "<" if scale < 0 else ">"
        data = struct.unpack(f"{fmt}{w * h}f", f.read(4 * w * h))
    return w, h, data


def write_pfm(path, w, h, data):
    """A little-endian greyscale PFM of `data` (rows bottom to top)."""
    with open(path, "wb") as f:
        f.write(b"Pf\n%d %d\n-1\n" % (w, h))
        f.write(struct.pack(f"<{w * h}f", *data))


def crop_pfm(src, dst, h, w):
    """The top-left `h x w` of the PFM `src`, written to `dst`."""
    sw, sh, data = read_pfm(src)
    assert h <= sh and w <= sw, f"{src}: {sw}x{sh} is smaller than the crop {w}x{h}"
    # Image row r (top 0) is stored row sh - 1 - r; the crop's rows bottom to top.
    rows = [data[(sh - 1 - r) * sw:][:w] for r in reversed(range(h))]
    write_pfm(dst, w, h, [v for row in rows for v in row])
