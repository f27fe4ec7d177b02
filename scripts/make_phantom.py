"""Write the synthetic whole-heart phantom shipped in ``assets/phantom/``.

``heart_t00.off`` .. ``heart_t33.off`` are one cardiac cycle of
:func:`lvstudio.engine.phantom.heart_frame` (end-diastole at t = 0, end-systole at t = 12), all
with the same vertices and faces; ``hard_<name>.off`` are the single-frame variants of
:data:`lvstudio.engine.phantom.HARD_VARIANTS`. Every file's header names each part's face range.
The output is deterministic: running the script again rewrites identical bytes (the tests
compare the files with what the generator produces).

After writing, the script prints each file's size and the LV cavity's volume (the endocardium
range extracted, its two orifices closed with :func:`lvstudio.engine.capping.cap_holes`).

Usage::

    python scripts/make_phantom.py              # writes assets/phantom/*.off
    python scripts/make_phantom.py --out DIR    # somewhere else
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "assets" / "phantom"
sys.path.insert(0, str(ROOT))

from lvstudio.engine.capping import cap_holes  # noqa: E402
from lvstudio.engine.extract import extract_faces  # noqa: E402
from lvstudio.engine.offio import read_off  # noqa: E402
from lvstudio.engine.phantom import (  # noqa: E402
    HARD_VARIANTS,
    PARTS,
    PhantomParams,
    heart_frame,
    write_hard_variants,
    write_series,
)


def cavity_volume(path: Path, first: int, last: int) -> float:
    """The capped LV cavity's volume in mL, read back from the file."""
    lv = extract_faces(read_off(path), faces=f"{first}-{last}").surface
    return cap_holes(lv).volume / 1000.0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    params = PhantomParams()
    series = write_series(args.out, params)
    hard = write_hard_variants(args.out)
    print(f"wrote {len(series) + len(hard)} files to {args.out} in "
          f"{time.perf_counter() - start:.1f} s")  # fmt: skip
    _, ranges = heart_frame(0, params)
    for number, name in enumerate(PARTS, start=1):
        print(f"  part {number}: faces {ranges[name][0]}-{ranges[name][1]}: {name}")
    volumes = [cavity_volume(p, *ranges["lv_endocardium"]) for p in series]
    es = min(range(len(volumes)), key=volumes.__getitem__)
    edv, esv = volumes[0], volumes[es]
    print(f"  EDV {edv:.1f} mL, ESV {esv:.1f} mL at t = {es}, EF {100 * (edv - esv) / edv:.1f} %")
    print("  volumes (mL): " + " ".join(f"{v:.1f}" for v in volumes))
    total = sum(p.stat().st_size for p in series)
    print(f"  series: {total / 1e6:.2f} MB ({total / len(series) / 1e3:.0f} kB per frame)")
    for (name, variant), path in zip(HARD_VARIANTS.items(), hard, strict=True):
        first, last = heart_frame(0, variant)[1]["lv_endocardium"]
        print(f"  {path.name}: {path.stat().st_size / 1e3:.0f} kB, LV faces {first}-{last}, "
              f"cavity {cavity_volume(path, first, last):.1f} mL ({name})")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
