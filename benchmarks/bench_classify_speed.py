"""The cost of a classify3d iteration against a refine iteration on the same particles.

Runs, in memory on one particle STAR and start map, two refine iterations and two
classify3d iterations with K = 2 and K = 4 (the same options; the second iteration of each
is timed: global search, with the class evidence and, for K > 1, the junk test), and
measures the share ``s`` of a refine iteration that classes can share: preparing the
images (FFT, CTF, whitening) for the E-step. Prints each time, the bound
``1.05 (s + K (1 - s))`` of the issue, the measured ratio, the E-step's GEMM rate against
the machine's sgemm peak measured in the same run, and peak RSS.

  python benchmarks/bench_classify_speed.py --particles mix/picked.star --reference consensus60.mrc
"""

from __future__ import annotations

import argparse
import resource
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from measure import gemm_gflops


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--particles", type=Path, required=True)
    ap.add_argument("--reference", type=Path, required=True)
    ap.add_argument("--k", type=int, nargs="+", default=[2, 4])
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    from cryoalign.io.mrc import read_map
    from cryoalign.io.relion import read_particles
    from cryoalign.refinement.class_iteration import ClassConfig, initial_class_state, iterate_classes
    from cryoalign.refinement.config import RefineConfig
    from cryoalign.refinement.iteration import initial_state, iterate
    from cryoalign.refinement.plan import plan_iteration
    from cryoalign.runs.inputs import particle_data
    particles = read_particles(args.particles)
    start, _ = read_map(args.reference)
    config = RefineConfig(threads=args.threads, final_iteration=False, kernel="numpy")
    data = particle_data(particles, config)
    peak = gemm_gflops()
    state = initial_state(data, start, config)
    state, _ = iterate(state, data, config, True)
    t0 = time.perf_counter()
    second, _ = iterate(state, data, config, True)
    refine_s = time.perf_counter() - t0
    record = second.history[-1]
    d, pixel = particles.box_size, particles.pixel_size_angstrom
    plan = plan_iteration(config, True, state.resolution_angstrom, d, pixel)
    t0 = time.perf_counter()
    for begin in range(0, len(particles), config.chunk_size):
        data.prepare(np.arange(begin, min(begin + config.chunk_size, len(particles))),
                     min(0.5, (plan.radius_shells + 2) / particles.box_size))
    share = (time.perf_counter() - t0) / refine_s
    rate = record.estep_flop / record.estep_seconds / 1e9
    print(f"refine iteration 2: {refine_s:.1f} s (E-step {record.estep_seconds:.1f} s at {rate:.1f} GFLOP/s "
          f"= {100 * rate / peak:.1f}% of sgemm's {peak:.0f} GFLOP/s); image preparation share "
          f"s = {share:.3f}")
    for k in args.k:
        for junk in (False, True):
            cc = ClassConfig(k=k, refine=config, flag_junk=junk)
            cs = initial_class_state(data, [start], cc)
            cs, _ = iterate_classes(cs, data, cc)
            t0 = time.perf_counter()
            cs, _ = iterate_classes(replace(cs), data, cc)
            seconds = time.perf_counter() - t0
            bound = 1.05 * (share + k * (1 - share))
            print(f"classify3d K={k} junk test {'on ' if junk else 'off'}: iteration 2 {seconds:.1f} s = "
                  f"{seconds / refine_s:.2f} x refine (bound {bound:.2f}; aim {1 + 0.5 * (k - 1):.2f})")
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
