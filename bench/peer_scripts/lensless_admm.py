"""Run inside the LenslessPiCam virtual environment that bench/peers.py creates.

    python lensless_admm.py JOB.json OUT.json

For each frame: LenslessPiCam's ADMM (``lensless.ADMM``, its TV prior and non-negativity,
default step sizes) with the FZA shadow at the focused distance as its PSF, for the job's
iteration count; writes the reconstruction next to the frame. Only numpy and lensless are
imported here.

The shadow's constant 1/2 and the frame's pedestal are removed first (PSF ``T - 1/2`` with
unit L2 norm, zero-mean data scaled to unit peak): with them, its ADMM only reconstructs the
pedestal (measured: 0 codes decoded), which is not a fair use of it.
"""

import json
import sys
import time

import numpy as np
from lensless import ADMM


def main() -> int:
    job = json.loads(open(sys.argv[1]).read())
    out = []
    for item in job["frames"]:
        frame = np.load(item["file"]).astype(np.float32)
        psf = np.load(item["psf"]).astype(np.float32)
        frame = frame - frame.mean()
        frame /= max(float(np.abs(frame).max()), 1e-12)
        psf = psf - 0.5
        psf /= max(float(np.linalg.norm(psf)), 1e-12)
        t0 = time.perf_counter()
        recon = ADMM(psf[None, :, :, None], pad=job.get("pad", True), **job.get("params", {}))
        recon.set_data(frame[None, :, :, None])
        image = recon.apply(n_iter=job["iterations"], disp_iter=None, plot=False)
        ms = 1e3 * (time.perf_counter() - t0)
        image = np.asarray(image).reshape(frame.shape)
        np.save(item["out"], image.astype(np.float32))
        out.append({"file": item["file"], "ms": ms})
    open(sys.argv[2], "w").write(json.dumps({"rows": out}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
