#!/usr/bin/env python3
"""Writes small_room.pgm + small_room.yaml: a 4 m x 3 m room at 0.05 m/cell (80 x 60 cells) as
ROS map_server / Cartographer save it (P5 PGM, 0 = occupied, 254 = free, 205 = unknown).

World (origin [-0.5, -0.5, 0]): x in [-0.5, 3.5], y in [-0.5, 2.5].
* outer walls 0.1 m thick (cells 2 thick), the two right-most columns unknown (never scanned);
* an interior wall x in [1.4, 1.5], from the bottom wall up to y = 1.5;
* a box x in [2.5, 2.8], y in [1.8, 2.1].
Run it from anywhere: python3 make_small_room.py
"""
import os

W, H = 80, 60
FREE, OCC, UNKNOWN = 254, 0, 205


def cell(col, row):
    if col >= 78:
        return UNKNOWN
    if col < 2 or col >= 76 or row < 2 or row >= 58:
        return OCC
    if 38 <= col < 40 and 20 <= row < 58:
        return OCC
    if 60 <= col < 66 and 8 <= row < 14:
        return OCC
    return FREE


here = os.path.dirname(os.path.abspath(__file__))
pixels = bytes(cell(c, r) for r in range(H) for c in range(W))
with open(os.path.join(here, "small_room.pgm"), "wb") as f:
    f.write(b"P5\n# CREATOR: make_small_room.py 0.050 m/pix\n%d %d\n255\n" % (W, H))
    f.write(pixels)
with open(os.path.join(here, "small_room.yaml"), "w") as f:
    f.write(
        "image: small_room.pgm\n"
        "resolution: 0.050000\n"
        "origin: [-0.500000, -0.500000, 0.000000]\n"
        "negate: 0\n"
        "occupied_thresh: 0.65\n"
        "free_thresh: 0.196\n"
    )
