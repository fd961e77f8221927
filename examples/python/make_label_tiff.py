#!/usr/bin/env python3
"""Writes one small labelled volume in the ways beamline tools write them, for grainforce's tests.

Usage: make_label_tiff.py OUTDIR

The volume (z, y, x) = (9, 13, 17) holds a few boxes and balls with labels up to 70000 (so that
the 32-bit files need 32 bits), 0 = pore. Written to OUTDIR:
  reference_u32.raw        the labels as little-endian uint32, C order (z, y, x): the truth
  labels_u16.tif           tifffile, uint16, uncompressed, one page per z-slice, labels % 60000
                           (still distinct; truth in reference_u16.raw)
  labels_u16_zlib.tif      same, zlib (deflate) compression
  labels_u16_lzw.tif       same, LZW compression (needs imagecodecs; skipped if absent)
  labels_u16_tiled_be.tif  same, big-endian, 16×16 tiles
  labels_u8.tif            uint8 labels (labels % 251 + 1 where non-zero, still distinct)
  labels_u32.tif           uint32, zlib, rows per strip 3
  labels_i32.tif           int32 (as scikit-image writes labels)
  reference_u16.raw, reference_u8.raw   little-endian truths for the narrow files
  labels.h5                h5py: /labels (uint16, chunked (4, 8, 8), gzip), /seg/labels32
                           (uint32, chunked, shuffle + gzip), /float (float32, not labels)
"""
import os
import sys

import numpy as np
import tifffile


def volume():
    z, y, x = np.mgrid[0:9, 0:13, 0:17]
    v = np.zeros((9, 13, 17), dtype=np.uint32)
    v[1:5, 2:7, 3:9] = 70000
    v[1:5, 2:7, 9:12] = 12
    v[5:8, 2:6, 3:8] = 3
    ball = (x - 12.3) ** 2 + (y - 9.1) ** 2 + (z - 4.2) ** 2 <= 3.4 ** 2
    v[ball] = 40001
    v[0, 0, 0] = 5  # a one-voxel grain in a corner
    return v


def main(out):
    os.makedirs(out, exist_ok=True)
    v = volume()
    v.astype("<u4").tofile(os.path.join(out, "reference_u32.raw"))
    v16 = (v % 60000).astype(np.uint16)
    v16.astype("<u2").tofile(os.path.join(out, "reference_u16.raw"))
    v8 = np.where(v > 0, v % 251 + 1, 0).astype(np.uint8)
    v8.astype("u1").tofile(os.path.join(out, "reference_u8.raw"))
    p = lambda n: os.path.join(out, n)
    tifffile.imwrite(p("labels_u16.tif"), v16)
    tifffile.imwrite(p("labels_u16_zlib.tif"), v16, compression="zlib")
    try:
        tifffile.imwrite(p("labels_u16_lzw.tif"), v16, compression="lzw")
    except Exception as e:  # imagecodecs missing
        print("skipping LZW:", e)
        if os.path.exists(p("labels_u16_lzw.tif")):
            os.remove(p("labels_u16_lzw.tif"))
    tifffile.imwrite(p("labels_u16_tiled_be.tif"), v16, byteorder=">", tile=(16, 16))
    tifffile.imwrite(p("labels_u8.tif"), v8)
    tifffile.imwrite(p("labels_u32.tif"), v, compression="zlib", rowsperstrip=3)
    tifffile.imwrite(p("labels_i32.tif"), v.astype(np.int32))
    import h5py

    with h5py.File(p("labels.h5"), "w") as f:
        f.create_dataset("labels", data=v16, chunks=(4, 8, 8), compression="gzip")
        g = f.create_group("seg")
        g.create_dataset("labels32", data=v, chunks=(2, 13, 17), shuffle=True, compression="gzip", compression_opts=6)
        f.create_dataset("float", data=v.astype(np.float32))
        f.create_dataset("flat", data=v[0])


if __name__ == "__main__":
    main(sys.argv[1])
