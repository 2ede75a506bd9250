"""Check that `harvest segment`'s outputs stay the same across a code change (a before/after tool, not a test).

    python3 benchmarks/segment_same_outputs.py run /tmp/seg_before      # on the old code
    python3 benchmarks/segment_same_outputs.py run /tmp/seg_after       # on the new code
    python3 benchmarks/segment_same_outputs.py compare /tmp/seg_before /tmp/seg_after

`run` segments every source kind in samples/ (image folder, COCO data set, ROS1 bag, ROS2 bag, the real orchard
tiles) and 8 frames of 640x480 made as in segment_bench.py, at --batch 1 and 4, with --overlays, into OUT/<case>.
`compare` checks each case's predictions.json (every number within 1e-4, everything else equal; the RLE strings
equal), semantic PNG bytes and overlay JPEG bytes; the `info` block's timings and paths are not compared.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SOURCES = {
    "folder": "samples/synth/color",
    "coco": "samples/synth/annotations.json",
    "ros1": "samples/synth_ros1/recording.bag",
    "ros2": "samples/synth_ros2/recording",
    "orchard": "samples/orchard/images",
}


def run(out: Path) -> None:
    from segment_bench import make_frames

    out.mkdir(parents=True, exist_ok=True)
    frames = out / "_frames640x480"
    frames.mkdir(exist_ok=True)
    make_frames(frames, 8)
    sources = {**SOURCES, "vga": str(frames)}
    for name, src in sources.items():
        for batch in (1, 4):
            dest = out / f"{name}_b{batch}"
            cmd = [sys.executable, "-m", "harvestcli.cli", "segment", src, "--out", str(dest), "--batch", str(batch),
                   "--overlays", "--no-progress", "--device", "cpu"]
            subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
            print(f"{name} batch {batch} -> {dest}")


def _close(a, b, where: str, bad: list[str], tol: float = 1e-4) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            bad.append(f"{where}: keys {sorted(a)} vs {sorted(b)}")
            return
        for k in a:
            _close(a[k], b[k], f"{where}.{k}", bad, tol)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            bad.append(f"{where}: length {len(a)} vs {len(b)}")
            return
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{where}[{i}]", bad, tol)
    elif isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        if abs(a - b) > tol:
            bad.append(f"{where}: {a} vs {b}")
    elif a != b:
        bad.append(f"{where}: {a!r} vs {b!r}")


def compare(a_root: Path, b_root: Path) -> int:
    cases = sorted(p.name for p in a_root.iterdir() if p.is_dir() and not p.name.startswith("_"))
    failures = 0
    for case in cases:
        a, b = a_root / case, b_root / case
        bad: list[str] = []
        pa, pb = (json.loads((d / "predictions.json").read_text()) for d in (a, b))
        for d in (pa, pb):
            d.pop("info", None)
        _close(pa, pb, "predictions", bad)
        files = 0
        for sub in ("semantic", "overlays"):
            na = sorted(p.name for p in (a / sub).iterdir())
            nb = sorted(p.name for p in (b / sub).iterdir())
            if na != nb:
                bad.append(f"{sub}/: {na} vs {nb}")
                continue
            for n in na:
                files += 1
                if (a / sub / n).read_bytes() != (b / sub / n).read_bytes():
                    bad.append(f"{sub}/{n}: bytes differ")
        n_ann = len(pa["annotations"])
        print(f"{case}: {'SAME' if not bad else 'DIFFERENT'} ({len(pa['images'])} images, {n_ann} annotations, "
              f"{files} PNG/JPEG files)")
        for line in bad[:10]:
            print("   ", line)
        failures += bool(bad)
    print("all cases the same" if not failures else f"{failures} of {len(cases)} cases differ")
    return 1 if failures else 0


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "run":
        run(Path(sys.argv[2]))
    elif len(sys.argv) == 4 and sys.argv[1] == "compare":
        sys.exit(compare(Path(sys.argv[2]), Path(sys.argv[3])))
    else:
        sys.exit(__doc__)
