"""Run inside the PyHoloscope virtual environment that bench/peers.py creates.

    python pyholoscope_focus.py JOB.json OUT.json

For each frame of the job, PyHoloscope's own focus search (``find_focus``: bounded Brent on
its Fresnel propagator, ``max_iter`` evaluations) with the FZA's depth variable: Fresnel
propagation by ``lambda z`` equals FZA back propagation at ``r1'^2``, so the job gives a
nominal wavelength and the depth range ``r1'^2 / lambda``. A frame may give its own pixel
pitch (``pitch_mm``, else the job's), so one run (one import of PyHoloscope, which compiles
for seconds) serves frames of several pitches. Only numpy and pyholoscope are imported here.
"""

import json
import sys
import time

import numpy as np
import pyholoscope


def main() -> int:
    job = json.loads(open(sys.argv[1]).read())
    out = []
    for item in job["frames"]:
        frame = np.load(item["file"]).astype(np.float32)
        frame -= frame.mean()
        row = {"file": item["file"]}
        for method in job["methods"]:
            t0 = time.perf_counter()
            depth = pyholoscope.find_focus(
                frame,
                job["wavelength_mm"],
                item.get("pitch_mm", job["pitch_mm"]),
                tuple(job["depth_range"]),
                method,
                propagation_method="fresnel",
                max_iter=job["max_iter"],
            )
            row[method] = {"depth": float(depth), "ms": 1e3 * (time.perf_counter() - t0)}
        out.append(row)
    open(sys.argv[2], "w").write(
        json.dumps(
            {
                "version": pyholoscope.__version__ if hasattr(pyholoscope, "__version__") else "1.1.3",
                "rows": out,
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
