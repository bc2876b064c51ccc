"""Peer for `emcal export-field`: SimpleITK (ITK's own NRRD / MetaImage
readers and DisplacementFieldTransform) reads the field and moves the
measured positions of a pose CSV; they are compared with the positions
`emcal correct` wrote for the same rows. An ITK transform file (.h5) is
read with ITK's transform reader, and the corrected positions are moved
back: compared with the measured ones.

usage: sitk_field_peer.py FIELD MEASURED_CSV CORRECTED_CSV
Both CSVs are emcal pose CSVs (transmitter frame); the transmitter frame
is RAS for Slicer, so points and displacements go to ITK's LPS with x and
y negated. Prints one JSON object; exit 3 when SimpleITK is missing.
"""

import csv
import json
import sys

try:
    import SimpleITK as sitk
except ImportError:
    print("SimpleITK is not installed", file=sys.stderr)
    sys.exit(3)


def rows(path):
    with open(path, newline="") as f:
        lines = [l for l in f if l.strip() and not l.lstrip().startswith("#")]
    return list(csv.DictReader(lines))


def stats(v):
    if not v:
        return {"count": 0, "max": None, "mean": None}
    return {"count": len(v), "max": max(v), "mean": sum(v) / len(v)}


def transform_file(field_path, measured_path, corrected_path):
    """An ITK transform file (.h5): read as ITK reads transforms; it maps
    corrected positions back to the measured ones."""
    transform = sitk.ReadTransform(field_path)
    inner = sitk.DisplacementFieldTransform(transform)
    field = inner.GetDisplacementField()
    lo = field.GetOrigin()
    hi = field.TransformIndexToPhysicalPoint([s - 1 for s in field.GetSize()])
    inside, everywhere, outside_grid = [], [], 0
    for m, c in zip(rows(measured_path), rows(corrected_path)):
        if m["valid"] != "1" or c["valid"] != "1":
            continue
        t = [float(c["x"]), float(c["y"]), float(c["z"])]
        lps = (-t[0], -t[1], t[2])
        if not all(a <= v <= b for a, v, b in zip(lo, lps, hi)):
            outside_grid += 1
            continue
        q = transform.TransformPoint(lps)
        back = (-q[0], -q[1], q[2])
        want = (float(m["x"]), float(m["y"]), float(m["z"]))
        err = sum((a - b) ** 2 for a, b in zip(back, want)) ** 0.5
        everywhere.append(err)
        if c["inside"] == "1":
            inside.append(err)
    info = {
        "transform": transform.GetName(),
        "size": list(field.GetSize()),
        "spacing": list(field.GetSpacing()),
        "direction": list(field.GetDirection()),
        "inside": stats(inside),
        "all": stats(everywhere),
        "outside_grid": outside_grid,
    }
    print(json.dumps(info))


def main():
    field_path, measured_path, corrected_path = sys.argv[1:4]
    if field_path.endswith(".h5"):
        transform_file(field_path, measured_path, corrected_path)
        return
    image = sitk.ReadImage(field_path)
    meta = {k: image.GetMetaData(k) for k in image.GetMetaDataKeys()}
    info = {
        "pixel_type": image.GetPixelIDTypeAsString(),
        "components": image.GetNumberOfComponentsPerPixel(),
        "size": list(image.GetSize()),
        "spacing": list(image.GetSpacing()),
        "origin": list(image.GetOrigin()),
        "direction": list(image.GetDirection()),
        "displacement_field_type": meta.get("displacement field type"),
        "intent_code": meta.get("intent_code"),
    }
    # the transform takes the image over; read geometry first
    lo = image.GetOrigin()
    hi = image.TransformIndexToPhysicalPoint([s - 1 for s in image.GetSize()])
    transform = sitk.DisplacementFieldTransform(sitk.Cast(image, sitk.sitkVectorFloat64))
    inside, everywhere, outside_grid = [], [], 0
    for m, c in zip(rows(measured_path), rows(corrected_path)):
        if m["valid"] != "1" or c["valid"] != "1":
            continue
        p = [float(m["x"]), float(m["y"]), float(m["z"])]
        lps = (-p[0], -p[1], p[2])
        if not all(a <= v <= b for a, v, b in zip(lo, lps, hi)):
            outside_grid += 1
            continue
        q = transform.TransformPoint(lps)
        moved = (-q[0], -q[1], q[2])
        want = (float(c["x"]), float(c["y"]), float(c["z"]))
        err = sum((a - b) ** 2 for a, b in zip(moved, want)) ** 0.5
        everywhere.append(err)
        if c["inside"] == "1":
            inside.append(err)

    info["inside"] = stats(inside)
    info["all"] = stats(everywhere)
    info["outside_grid"] = outside_grid
    print(json.dumps(info))


main()
