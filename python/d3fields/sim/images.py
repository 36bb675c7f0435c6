"""PNG writing and drawing for the simulator's step images, with numpy only."""

import struct
import zlib

import numpy as np

from d3fields.files import write_atomic


def write_png(path, image):
    """Writes an (H, W, 3) uint8 image as an RGB PNG, through a temporary file and a rename."""
    image = np.ascontiguousarray(image, dtype=np.uint8)
    h, w = image.shape[:2]
    raw = b"".join(b"\x00" + image[y].tobytes() for y in range(h))

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    data = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    data += chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")
    write_atomic(path, data)


def disc(image, uv, radius, color):
    """Draws a filled disc at pixel (u, v) in place."""
    h, w = image.shape[:2]
    u, v = float(uv[0]), float(uv[1])
    if not (np.isfinite(u) and np.isfinite(v)):
        return
    u0, u1 = max(int(u - radius), 0), min(int(u + radius) + 1, w)
    v0, v1 = max(int(v - radius), 0), min(int(v + radius) + 1, h)
    if u0 >= u1 or v0 >= v1:
        return
    yy, xx = np.mgrid[v0:v1, u0:u1]
    inside = (xx - u) ** 2 + (yy - v) ** 2 <= radius * radius
    image[v0:v1, u0:u1][inside] = color


def cross(image, uv, radius, color):
    """Draws a '+' of half-length `radius` at pixel (u, v) in place."""
    h, w = image.shape[:2]
    u, v = int(round(float(uv[0]))), int(round(float(uv[1])))
    r = int(radius)
    if 0 <= v < h:
        image[v, max(u - r, 0) : min(u + r + 1, w)] = color
    if 0 <= u < w:
        image[max(v - r, 0) : min(v + r + 1, h), u] = color


# Instance colours: a fixed palette indexed by consistent instance id (grey for 0).
PALETTE = np.array(
    [[128, 128, 128], [230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48],
     [145, 30, 180], [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 212]],
    np.uint8,
)


def instance_color(i):
    return PALETTE[1 + (int(i) - 1) % (len(PALETTE) - 1)] if i > 0 else PALETTE[0]
