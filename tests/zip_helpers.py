"""Zips laid out like a TruckSim ``Results`` folder, built from ``hitchfit generate`` output
(for the zip reader's tests in tests/model and the upload's in tests/app and tests/e2e)."""

from __future__ import annotations

import io
import json
import uuid
import zipfile
from pathlib import Path

from model.reference import generate_dataset

FORMATS = {"csv": 10000.0, "erd": 20000.0, "vs": 30000.0}  # one load case per format


def generate_formats(root: Path) -> dict[str, Path]:
    """``hitchfit generate`` output in each format (three speeds of one payload each)."""
    out = {}
    for fmt, payload in FORMATS.items():
        d = root / fmt
        d.mkdir(parents=True, exist_ok=True)
        generate_dataset(d, fmt=fmt, payloads_kg=[payload], interval_s=0.05)
        out[fmt] = d
    return out


def results_zip(generated: dict[str, Path], *, manifest: bool = True,
                extra: tuple[tuple[str, bytes], ...] = ()) -> tuple[bytes, dict]:
    """Each run in ``Results/Run_<uuid>/LastRun.*`` with a ``.par`` beside it, a picture, and a
    ``manifest.json`` keyed by paths in the zip. Returns the bytes and {member: (payload_kg,
    speed_kmh, thesis name)}."""
    buf = io.BytesIO()
    runs: dict[str, tuple[float, float, str]] = {}
    entries = []
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for d in generated.values():
            for entry in json.loads((d / "manifest.json").read_text())["runs"]:
                folder = f"Results/Run_{uuid.UUID(int=len(runs) * 7919 + 1)}"
                for file in entry["files"]:
                    zf.write(d / file, f"{folder}/LastRun{Path(file).suffix}")
                primary = f"{folder}/LastRun{Path(entry['file']).suffix}"
                zf.writestr(f"{folder}/LastRun.par", "PARSFILE\nEND\n")
                runs[primary] = (entry["payload_kg"], entry["speed_kmh"], entry["name"])
                entries.append({"file": primary, "payload_kg": entry["payload_kg"],
                                "speed_kmh": entry["speed_kmh"]})
        zf.writestr("Results/picture.png", b"\x89PNG\r\n\x1a\n" + bytes(64))
        if manifest:
            zf.writestr("manifest.json", json.dumps({"runs": entries}))
        for name, data in extra:
            zf.writestr(name, data)
    return buf.getvalue(), runs


def zip_of(members: dict[str, bytes], *, method: int = zipfile.ZIP_DEFLATED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", method) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()
