"""Phase-flipped images, flagged, refine like the same images unflipped (issue 33 §3).

Run from the repository root:

    python benchmarks/measure_phase_flip.py [--n 1000] [--snr 0.1] [--box 32] [--work DIR]

Simulates CFTR (Fourier-cropped to ``--box``, CTF, origins up to ±1.5 px, seed 8), flips
the noisy images by sign(CTF) with numpy, and runs ``cryoalign.refine`` three times from
the truth low-passed to 40 Å with the same seed and the default schedule (global search
first): on the images as recorded, on the flipped images with ``phase_flipped=True``, and
on the flipped images without the flag (what the code did before the flag was read).
Prints each run's median angular error against the truth and the median pose difference
between the flagged run and the unflipped one.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cryoalign.density.phantom import load_phantom  # noqa: E402
from cryoalign.fourier.filters import fourier_crop, lowpass  # noqa: E402
from cryoalign.geometry.rotations import euler_to_matrix, geodesic_distance_deg  # noqa: E402
from cryoalign.io.relion import load_particle_images, read_particles  # noqa: E402
from cryoalign.optics.ctf import ctf_2d  # noqa: E402
from cryoalign.runs.datasets import write_spa_dataset  # noqa: E402
from cryoalign.runs.refine_run import refine  # noqa: E402
from cryoalign.simulate.particles2d import SPAConfig  # noqa: E402
from cryoalign.validate.poses import evaluate_poses  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--n", type=int, default=1000)
    parser.add_argument("--snr", type=float, default=0.1)
    parser.add_argument("--box", type=int, default=32)
    parser.add_argument("--work", type=Path, default=None)
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp())
    volume, pixel = load_phantom()
    small, pixel = fourier_crop(volume, args.box), pixel * volume.shape[0] / args.box
    write_spa_dataset(work / "sim", small, pixel, SPAConfig(n_particles=args.n, snr=args.snr,
                                                            max_shift_px=1.5, seed=8))
    truth = read_particles(work / "sim" / "particles.star")
    images = load_particle_images(truth, np.arange(len(truth)))
    c = ctf_2d(truth.ctf, args.box, pixel)
    spectra = np.fft.rfft2(np.fft.ifftshift(images, axes=(-2, -1)))
    flip = np.fft.fftshift(np.fft.irfft2(spectra * np.sign(c), s=(args.box,) * 2),
                           axes=(-2, -1)).astype(np.float32)
    start = lowpass(small, 40.0, pixel)
    options = dict(diameter_angstrom=170.0, threads=2, seed=3)
    runs = {"unflipped": refine(truth, start, images=images, **options),
            "flipped, flagged": refine(truth.with_ctf_flags(phase_flipped=True), start, images=flip,
                                       **options),
            "flipped, no flag": refine(truth, start, images=flip, **options)}
    for name, result in runs.items():
        summary = evaluate_poses(result.particles, truth).summary()
        print(f"{name:18s} median angular error {summary['median_angular_error_deg']:.4f} deg, "
              f"{result.iterations} iterations, {result.resolution_angstrom:.2f} A")
    for name in ("flipped, flagged", "flipped, no flag"):
        diff = geodesic_distance_deg(euler_to_matrix(runs[name].particles.euler_deg),
                                     euler_to_matrix(runs["unflipped"].particles.euler_deg))
        print(f"{name:18s} vs unflipped: median pose difference {np.median(diff):.4f} deg, "
              f"90th percentile {np.percentile(diff, 90):.4f} deg")


if __name__ == "__main__":
    main()
