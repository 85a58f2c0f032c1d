"""Post-processing beside RELION 3.1: `cryoalign mask` + `cryoalign postprocess` against
`relion_postprocess --mask M --auto_bfac` on the same inputs, and
`--local-resolution` against `relion_postprocess --locres`.

Datasets (each simulated and refined here unless the folder holds them already; 64 px,
3 Å/px, SNR 0.05 unless stated, CTF 1-3 µm, origins ±3 px, refined from the truth
low-passed to 40 Å):

- ``cftr``: the shipped CFTR map, 5,000 particles (simulation seed 501, the ab initio
  benchmark's 5k set);
- ``domain``: the same map with the domain below z = 28 px (about 40% of the mass)
  low-passed to 15 Å (a 2-px cosine blend), 5,000 particles (seed 601);
- ``cftr_snr01``: the CFTR map at SNR 0.01, 5,000 particles (seed 701): a resolution short
  of Nyquist, where a tight mask's uncorrected FSC can be seen to run past it;
- ``domain_large``: as ``domain`` below z = 36 px (72 Å thick, about 60% of the mass),
  seed 801: a domain wider than RELION's default local-resolution window (75 Å across).
- ``blobs_domain``: a second structure (:func:`measure.blob_structure` with 300 blobs of
  1.2 px, an ellipsoid 154 Å long in z), its part below z = 28 px low-passed to 15 Å,
  seed 901.

For each: a mask from the refined map (``cryoalign mask --auto --lowpass 15 --extend 3
--soft-edge 6``), a tight hard one (the same threshold, no extension, no edge: it cuts into
the density) and a hard one on the envelope (0.05 x the maximum, no extension, no edge); both
programs on the unfiltered half maps. Prints the corrected-FSC RMS difference,
both resolutions and B-factors, the same against RELION repeated over 10 random seeds
(its spread from seed to seed), the tight-mask figures, the local-resolution medians
(ours by the default band method and by the windowed one, and RELION's) inside and outside
the domain, or inside the mask where there is none, and wall time and peak RSS of each.

    python benchmarks/bench_postprocess.py --work /tmp/pp [--cases cftr domain ...] [--data-only]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from measure import blob_structure, run_measured, simulate_spa, spa_workspace  # noqa: E402

from cryoalign.fourier.filters import lowpass  # noqa: E402
from cryoalign.io.fsc_table import read_fsc_csv  # noqa: E402
from cryoalign.io.mrc import read_map, write_map  # noqa: E402
from cryoalign.reconstruct.masks import AUTO_THRESHOLD_FRACTION  # noqa: E402

#: the blurred domain of each domain case: the map below this z (px) low-passed to 15 Å
DOMAIN_BELOW_Z_PX = {"domain": 28, "domain_large": 36, "blobs_domain": 28}
#: the second structure of ``blobs_domain`` (``measure.blob_structure`` arguments)
BLOBS = dict(n_blobs=300, seed=11, sigma_px=1.2)
DOMAIN_LOWPASS_ANGSTROM = 15.0
#: the B-factor fit's low end (Å) where 10 Å leaves too few shells (a 13-Å map)
FIT_LOW_ANGSTROM = {"cftr_snr01": 25.0}
#: the hard mask on the density's envelope: this fraction of the 15-Å low-passed maximum (the
#: ``tight`` one is ``--auto``'s 0.2, which cuts into the density)
ENVELOPE_FRACTION = 0.05
#: RELION's loose-mask run is repeated with this many ``--random_seed``s (its one phase
#: randomisation moves its corrected FSC by a few hundredths per shell)
RELION_SEEDS = 10
CASES = {"cftr": ("truth.mrc", 501, 0.05), "domain": ("truth_domain.mrc", 601, 0.05),
         "cftr_snr01": ("truth.mrc", 701, 0.01), "domain_large": ("truth_domain_large.mrc", 801, 0.05),
         "blobs_domain": ("truth_blobs_domain.mrc", 901, 0.05)}


def domain_weight(box: int, below_z_px: float, blend_px: float = 2.0) -> np.ndarray:
    """``(D, D, D)`` weight of the blurred domain: 1 below z = ``below_z_px``, a raised-cosine
    blend ``blend_px`` wide, 0 above."""
    z = np.arange(box, dtype=np.float64)[:, None, None] * np.ones((1, box, box))
    t = np.clip((z - below_z_px) / blend_px + 0.5, 0.0, 1.0)
    return 0.5 * (1.0 + np.cos(np.pi * t))


def write_domain_truth(work: Path, case: str) -> None:
    """``truth_CASE.mrc``: the truth with the case's domain low-passed; ``start40_CASE.mrc``
    and ``CASE_weight.mrc``."""
    truth, pixel = read_map(work / "truth.mrc")
    if case == "blobs_domain":
        truth = blob_structure(truth.shape[0], **BLOBS)
    w = domain_weight(truth.shape[0], DOMAIN_BELOW_Z_PX[case])
    blurred = w * lowpass(truth, DOMAIN_LOWPASS_ANGSTROM, pixel) + (1.0 - w) * truth
    write_map(work / f"truth_{case}.mrc", blurred, pixel)
    write_map(work / f"start40_{case}.mrc", lowpass(blurred, 40.0, pixel), pixel)
    write_map(work / f"{case}_weight.mrc", w, pixel)


def refined_run(work: Path, case: str, cli: list[str], env: dict, n: int) -> Path:
    """Simulate and refine ``case`` unless done; return the run folder."""
    truth, seed, snr = CASES[case]
    sim, run = f"sim_{case}_n{n}", work / f"refine_{case}_n{n}"
    simulate_spa(work, sim, n, snr, cli, env, seed=seed, map_name=truth)
    if not (run / "particles.star").exists():
        start = f"start40_{case}.mrc" if case in DOMAIN_BELOW_Z_PX else "start40.mrc"
        args = ["-q", "refine", "--particles", f"{sim}/particles.star", "--out", run.name, "--diameter",
                "160", "--seed", "1", "--threads", "2", "--reference", start]
        wall, rss = run_measured(cli + args, work, env)
        print(f"{case}: refine {n} particles: {wall:.0f} s, peak {rss:.0f} MiB", flush=True)
    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--n", type=int, default=5000)
    ap.add_argument("--cases", nargs="+", choices=tuple(CASES), default=list(CASES))
    ap.add_argument("--data-only", action="store_true", help="simulate and refine, nothing more")
    args = ap.parse_args()
    work, cli, env = spa_workspace(args.work, "bench_postprocess_", ROOT, "cftr")
    for case in DOMAIN_BELOW_Z_PX:
        write_domain_truth(work, case)
    runs = {case: refined_run(work, case, cli, env, args.n) for case in args.cases}
    if args.data_only:
        print(json.dumps({k: str(v) for k, v in runs.items()}))
        return
    figures = {case: compare(work, case, run, cli, env) for case, run in runs.items()}
    (work / "bench_postprocess.json").write_text(json.dumps(figures, indent=2, default=float) + "\n")


def relion_postprocess(work: Path, halves: list[str], mask: str, out: str, *extra: str) -> tuple[dict, float]:
    """Run ``relion_postprocess`` into ``work/out/postprocess``; its STAR blocks and wall time."""
    from cryoalign.io.star import read_star

    (work / out).mkdir(exist_ok=True)
    wall, _ = run_measured(["relion_postprocess", "--i", halves[0], "--i2", halves[1], "--mask", mask,
                            "--o", f"{out}/postprocess", *extra], work)
    star = work / out / "postprocess.star"            # not written by --locres
    return (read_star(star) if star.exists() else {}), wall


def ours(work: Path, halves: list[str], mask: str, out: str, cli: list[str], env: dict, *extra: str):
    """Run ``cryoalign postprocess`` into ``work/out``; its summary, FSC table, wall time, peak RSS."""
    wall, rss = run_measured(cli + ["-q", "postprocess", "--half1", halves[0], "--half2", halves[1], "--mask",
                                    mask, "--out", out, *extra], work, env)
    return (
        json.loads((work / out / "postprocess.json").read_text()),
        read_fsc_csv(work / out / "fsc.csv"),
        wall,
        rss,
    )


def compare(work: Path, case: str, run: Path, cli: list[str], env: dict) -> dict:
    """Both programs on ``run``'s unfiltered halves with a loose mask and a tight hard one,
    and local resolution; print and return the figures."""
    halves = [str(run / f"half{h}_unfil.mrc") for h in (1, 2)]
    refined, pixel = read_map(run / "map.mrc")
    length = refined.shape[0] * pixel  # shell i is at length / i Å
    run_measured(
        cli + ["mask", "--map", str(run / "map.mrc"), "--out", f"mask_{case}.mrc", "--auto"], work, env
    )
    peak = float(lowpass(refined, 15.0, pixel).max())
    for label, fraction in (("tight", AUTO_THRESHOLD_FRACTION), ("envelope", ENVELOPE_FRACTION)):
        hard = ["--threshold", str(fraction * peak), "--extend", "0", "--soft-edge", "0"]
        run_measured(cli + ["mask", "--map", str(run / "map.mrc"), "--out", f"{label}_{case}.mrc", *hard],
                     work, env)
    out = {}
    fit_low = FIT_LOW_ANGSTROM.get(case, 10.0)
    for label in ("loose", "tight", "envelope"):
        mask = f"{'mask' if label == 'loose' else label}_{case}.mrc"
        summary, curves, wall, rss = ours(work, halves, mask, f"ours_{case}_{label}", cli, env,
                                          "--fit-low", str(fit_low))
        star, relion_wall = relion_postprocess(work, halves, mask, f"relion_{case}_{label}", "--auto_bfac",
                                               "--autob_lowres", str(fit_low))
        theirs = star["fsc"]["rlnFourierShellCorrelationCorrected"].to_numpy(float)
        relion_res = float(star["general"]["rlnFinalResolution"][0])
        row = dict(
            resolution=summary["resolution_angstrom"],
            relion_resolution=relion_res,
            shells_apart=length / summary["resolution_angstrom"] - length / relion_res,
            bfactor=summary["bfactor"],
            relion_bfactor=float(star["general"]["rlnBfactorUsedForSharpening"][0]),
            # the curve each program reads its resolution from (RELION's column holds the
            # unmasked FSC where that reaches further, as ours does)
            corrected_rms=float(np.sqrt(np.mean((curves[summary["fsc_used"]].values - theirs) ** 2))),
            masked_resolution=summary["masked_resolution_angstrom"],
            corrected_resolution=summary["corrected_resolution_angstrom"],
            fsc_used=summary["fsc_used"],
            unmasked_resolution=summary["unmasked_resolution_angstrom"],
            wall_s=wall,
            peak_rss_mib=rss,
            relion_wall_s=relion_wall,
        )
        out[label] = row
        print(
            f"{case}, {label} mask: ours {row['resolution']:.2f} Å ({row['fsc_used']}; corrected "
            f"{row['corrected_resolution']:.2f} Å), B {row['bfactor']:.1f} Å² (masked "
            f"{row['masked_resolution']:.2f} Å, unmasked {row['unmasked_resolution']:.2f} Å; {wall:.1f} s, "
            f"{rss:.0f} MiB) | RELION {relion_res:.2f} Å, B {row['relion_bfactor']:.1f} Å² "
            f"({relion_wall:.1f} s) | "
            f"{row['shells_apart']:+.2f} shells, corrected-FSC RMS {row['corrected_rms']:.4f}",
            flush=True,
        )
    out["loose"].update(relion_seed_spread(work, case, halves, f"mask_{case}.mrc", fit_low,
                                           read_fsc_csv(work / f"ours_{case}_loose" / "fsc.csv")))
    loose = length / out["loose"]["corrected_resolution"]
    for label in ("tight", "envelope"):
        out[f"{label}_vs_loose_shells"] = length / out[label]["corrected_resolution"] - loose
        out[f"{label}_masked_vs_loose_shells"] = length / out[label]["masked_resolution"] - loose
        print(
            f"{case}: {label} mask's corrected FSC crosses 0.143 "
            f"{out[f'{label}_vs_loose_shells']:+.2f} shells "
            f"from the loose mask's corrected FSC; its uncorrected masked one "
            f"{out[f'{label}_masked_vs_loose_shells']:+.2f} shells",
            flush=True,
        )
    out["local"] = local_figures(work, case, halves, f"mask_{case}.mrc", cli, env)
    return out


def relion_seed_spread(work: Path, case: str, halves: list[str], mask: str, fit_low: float,
                       curves: dict) -> dict:
    """RELION's loose-mask run again with ``--random_seed 1..RELION_SEEDS``: the RMS of our
    corrected FSC against each seed's and against their mean, RELION's seed-to-seed RMS,
    and the range of its resolution and B-factor. Both corrected FSCs by RELION's formula
    from the same randomisation shell (RELION's ``Corrected`` column holds the unmasked FSC
    where it falls back to it)."""
    from cryoalign.io.star import read_star
    from cryoalign.validate.mask_correction import corrected_values, randomisation_shell

    shell = randomisation_shell(curves["unmasked"].values)
    if shell is None:
        return {}
    ours = corrected_values(curves["masked"].values, curves["phase randomised masked"].values, shell)
    theirs, bfactors, resolutions = [], [], []
    for seed in range(1, RELION_SEEDS + 1):
        out = f"relion_{case}_seeds/s{seed}"
        (work / out).parent.mkdir(exist_ok=True)
        run_measured(["relion_postprocess", "--i", halves[0], "--i2", halves[1], "--mask", mask, "--o", out,
                      "--auto_bfac", "--autob_lowres", str(fit_low), "--random_seed", str(seed)], work)
        star = read_star(work / f"{out}.star")
        fscs = star["fsc"]
        theirs.append(corrected_values(fscs["rlnFourierShellCorrelationMaskedMaps"].to_numpy(float),
                                       fscs["rlnCorrectedFourierShellCorrelationPhaseRandomizedMaskedMaps"]
                                       .to_numpy(float), shell))
        bfactors.append(float(star["general"]["rlnBfactorUsedForSharpening"][0]))
        resolutions.append(float(star["general"]["rlnFinalResolution"][0]))

    def rms(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.sqrt(np.mean((a - b) ** 2)))

    row = dict(
        corrected_rms_vs_relion_seed_mean=rms(ours, np.mean(theirs, axis=0)),
        corrected_rms_vs_relion_seeds_median=float(np.median([rms(ours, t) for t in theirs])),
        relion_seed_to_seed_rms_median=float(np.median([rms(a, b) for i, a in enumerate(theirs)
                                                        for b in theirs[i + 1:]])),
        relion_seed_bfactor_range=[min(bfactors), max(bfactors)],
        relion_seed_bfactor_mean=float(np.mean(bfactors)),
        relion_seed_resolution_range=[min(resolutions), max(resolutions)],
    )
    print(
        f"{case}: RELION over {RELION_SEEDS} seeds: corrected-FSC RMS ours vs their mean "
        f"{row['corrected_rms_vs_relion_seed_mean']:.4f}, vs each (median) "
        f"{row['corrected_rms_vs_relion_seeds_median']:.4f}; RELION seed vs seed (median) "
        f"{row['relion_seed_to_seed_rms_median']:.4f}; "
        f"RELION's B {min(bfactors):.0f} to {max(bfactors):.0f} Å² (mean {np.mean(bfactors):.1f}), "
        f"resolution {min(resolutions):.2f} to {max(resolutions):.2f} Å",
        flush=True,
    )
    return row


def local_figures(work: Path, case: str, halves: list[str], mask_name: str, cli: list[str],
                  env: dict) -> dict:
    """Local resolution by our default (band) and windowed methods and RELION's --locres:
    medians inside and outside the blurred domain (a domain case), or inside the mask."""
    summary, _, wall, rss = ours(work, halves, mask_name, f"ours_{case}_locres", cli, env,
                                 "--local-resolution")
    _, _, window_wall, _ = ours(work, halves, mask_name, f"ours_{case}_locres_window", cli, env,
                                "--local-resolution", "--locres-method", "window")
    _, relion_wall = relion_postprocess(work, halves, mask_name, f"relion_{case}_locres", "--locres")
    mask = read_map(work / mask_name)[0] > 0.5
    if case in DOMAIN_BELOW_Z_PX:
        weight = read_map(work / f"{case}_weight.mrc")[0]
        parts = {"domain": mask & (weight > 0.99), "elsewhere": mask & (weight < 0.01)}
    else:
        parts = {"mask": mask}
    maps = {
        "ours": read_map(work / f"ours_{case}_locres" / "local_resolution.mrc")[0],
        "ours_window": read_map(work / f"ours_{case}_locres_window" / "local_resolution.mrc")[0],
        "relion": read_map(work / f"relion_{case}_locres" / "postprocess_locres.mrc")[0],
    }
    row = {
        f"{who}_{part}_median": float(np.median(m[sel]))
        for who, m in maps.items()
        for part, sel in parts.items()
    }
    row.update(
        global_resolution=summary["resolution_angstrom"],
        wall_s=wall,
        peak_rss_mib=rss,
        window_wall_s=window_wall,
        relion_wall_s=relion_wall,
        **{f"voxels_{part}": int(sel.sum()) for part, sel in parts.items()},
    )
    medians = "; ".join(
        f"{part}: ours {row[f'ours_{part}_median']:.2f}, "
        f"ours windowed {row[f'ours_window_{part}_median']:.2f}, "
        f"RELION {row[f'relion_{part}_median']:.2f}"
        for part in parts
    )
    print(
        f"{case}: local resolution (median, Å) {medians}; global {row['global_resolution']:.2f} Å; "
        f"ours {wall:.1f} s, {rss:.0f} MiB, windowed {window_wall:.1f} s, RELION {relion_wall:.1f} s",
        flush=True,
    )
    return row


if __name__ == "__main__":
    main()
