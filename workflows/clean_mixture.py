"""The cleaning path on a simulated mixture, command by command, as a user runs it:

    simulate map (x3) -> simulate mixture -> classify2d -> select -> abinitio --k 3 -> select
    --not-junk -> classify3d (from the ab initio classes that hold structure) -> select each
    class -> refine each class -> evaluate

Each step is the ``cryoalign`` command printed above it; a step whose output exists is
skipped, so an interrupted workflow picks up where it stopped. The 2D classes to keep are
chosen by eye from ``OUT/class2d/gallery.png`` (``--classes2d 1,4,7``); without that, every
2D class is kept and the junk is left to the 3D steps (the workflow says so). The
multi-class ab initio has one class more than the states, for the junk: its classes are
scored on held-out particles, and those labelled junk are removed before classify3d starts
from the others (the two largest; from the largest alone, with a consensus refinement
first, if only one holds structure). ``OUT/summary.json`` holds how many of each kind of
image (each state, noise boxes, junk protein) every selection kept and, per 3D class, the
state most of its particles came from, the share of them, and the refined map's errors
against that state's truth.

    python workflows/clean_mixture.py --out clean-mixture                   # the issue's size
    python workflows/clean_mixture.py --out small --n 300 --junk 60 --box 32 --k2d 10 \
        --classify3d-iter 8 --refine-iter 4                                  # minutes
"""

from __future__ import annotations

import argparse
import json
import shlex
from pathlib import Path

import numpy as np

from cryoalign.cli.main import main as cryoalign

MODEL = Path(__file__).resolve().parents[1] / "synthetic" / "6msm.pdb"   # CFTR, PDB 6MSM
DOMAIN = "A:1202-1450"       # NBD2: turned by --turn-deg in the second state
JUNK_DOMAIN = "A:389-645"    # NBD1 alone: the smaller protein among the junk


QUIET: list[str] = []       # ["-q"]: no progress bars


def step(done: Path, argv: list[str]) -> None:
    """Run ``cryoalign argv`` unless ``done`` exists; a failing step stops the workflow."""
    print(f"$ cryoalign {shlex.join(argv)}" + ("   # done" if done.exists() else ""), flush=True)
    if not done.exists() and cryoalign(QUIET + argv) != 0:
        raise SystemExit(f"cryoalign {argv[0]} failed; its message is above")


def resumable(folder: Path) -> list[str]:
    """``--continue`` for a run folder an interrupted step left behind."""
    return ["--continue"] if (folder / "run.json").exists() else []


def _image(name: str) -> tuple[int, str]:
    """An image's key, whatever folder its STAR names it from: (index, stack file name)."""
    index, stack = name.split("@")
    return int(index), Path(stack).name


def truth_of(selected: Path, truth: Path, out: Path) -> None:
    """Write to ``out`` the true poses of the particles in ``selected``, in its order."""
    from cryoalign.io.relion import read_particles, write_particles
    true = read_particles(truth)
    row = {_image(n): i for i, n in enumerate(true.image_names)}
    write_particles(out, true.take(np.array([row[_image(n)] for n in read_particles(selected).image_names])))


def class_states(classified: Path, truth: Path, k: int) -> list[tuple[int, float, int]]:
    """For each 3D class: (the true state most of its non-junk particles came from, their
    share, the class's size), the particles matched to the truth by image (index and stack)."""
    from cryoalign.io.relion import read_particles
    found, true = read_particles(classified), read_particles(truth)
    true_states = true.extra["rlnCryoalignTrueState"].astype(int)
    state_of = {_image(n): s for n, s in zip(true.image_names, true_states)}
    states = np.array([state_of[_image(name)] for name in found.image_names])
    kept = found.extra["rlnCryoalignJunk"].astype(int) == 0
    classes = found.extra["rlnClassNumber"].astype(int)
    out = []
    for c in range(1, k + 1):
        members = states[kept & (classes == c)]
        if len(members) == 0:
            out.append((0, 0.0, 0))
            continue
        counts = np.bincount(members, minlength=3)
        out.append((int(np.argmax(counts)), float(counts.max() / len(members)), len(members)))
    return out


def kinds_in(selected: Path, truth: Path) -> dict[str, int]:
    """How many images of each kind ``selected`` holds: per state, noise boxes, junk protein."""
    from cryoalign.io.relion import read_particles
    true = read_particles(truth)
    states = true.extra["rlnCryoalignTrueState"].astype(int)
    kinds = true.extra["rlnCryoalignJunkKind"].astype(str)
    labels = [f"state {s}" if s > 0 else str(k) for s, k in zip(states, kinds)]
    label_of = {_image(n): label for n, label in zip(true.image_names, labels)}
    found = [label_of[_image(n)] for n in read_particles(selected).image_names]
    return {label: found.count(label) for label in sorted(set(labels))}


def structure_classes(run: Path, k: int) -> list[int]:
    """The ``k`` largest classes (by held-out share) of an ab initio run that are not labelled
    junk (fewer if fewer hold structure)."""
    classes = json.loads((run / "metrics.json").read_text())["classes"]
    kept = sorted((c for c in classes if not c["junk"]), key=lambda c: -c["held_out_share"])
    return [c["class"] for c in kept[:k]]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("clean-mixture"))
    ap.add_argument("--n", type=int, default=2500, help="particles per state (2500)")
    ap.add_argument("--junk", type=int, default=500,
                    help="noise boxes, and as many junk-protein images (500)")
    ap.add_argument("--box", type=int, default=64, help="box in px (64; 3 Å/px at 64, scaled with the box)")
    ap.add_argument("--snr", type=float, default=0.05)
    ap.add_argument("--turn-deg", type=float, default=25.0, help="NBD2's turn in the second state (25)")
    ap.add_argument("--k2d", type=int, default=50, help="2D classes (50)")
    ap.add_argument("--classes2d", default=None, help="the 2D classes to keep, e.g. 1,4,7 (default: all)")
    ap.add_argument("--classify3d-iter", type=int, default=25)
    ap.add_argument("--refine-iter", type=int, default=None, help="refine's --max-iter (its default)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    args = ap.parse_args()
    QUIET[:] = ["-q"] if args.quiet else []
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    angpix = 3.0 * 64 / args.box
    diameter = str(round(0.85 * args.box * angpix))
    maps = {"a.mrc": [], "b.mrc": ["--turn-domain", DOMAIN, "--turn-deg", str(args.turn_deg)],
            "junk.mrc": ["--only-domain", JUNK_DOMAIN]}
    for name, extra in maps.items():
        step(out / name, ["simulate", "map", "--model", str(MODEL), "--angpix", str(angpix),
                          "--box", str(args.box), "--out", str(out / name), *extra])
    mix = out / "mix"
    step(mix / "simulation.json", ["simulate", "mixture", "--map", str(out / "a.mrc"),
                                   "--map", str(out / "b.mrc"), "--n", str(args.n), str(args.n),
                                   "--junk-noise", str(args.junk),
                                   "--junk-protein", str(args.junk), "--junk-map", str(out / "junk.mrc"),
                                   "--snr", str(args.snr), "--seed", str(args.seed), "--out", str(mix)])
    c2d = out / "class2d"
    step(c2d / "particles.star", ["classify2d", "--particles", str(mix / "picked.star"), "--k", str(args.k2d),
                                  "--diameter", diameter, "--seed", str(args.seed), "--out", str(c2d),
                                  *resumable(c2d)])
    print(f"# look at {c2d / 'gallery.png'} and keep the classes that show the protein")
    if args.classes2d is None:
        print("# --classes2d not given: every 2D class is kept; classify3d's junk test removes the junk")
        selection = ["--classes", ",".join(str(c) for c in range(1, args.k2d + 1))]
    else:
        selection = ["--classes", args.classes2d]
    kept = out / "kept2d.star"
    step(kept, ["select", "--particles", str(c2d / "particles.star"), *selection, "--out", str(kept)])
    ab = out / "abinitio3"
    step(ab / "particles.star", ["abinitio", "--particles", str(kept), "--k", "3", "--diameter", diameter,
                                 "--seed", str(args.seed), "--out", str(ab), *resumable(ab)])
    starts = structure_classes(ab, 2)
    if not starts:
        raise SystemExit(f"{ab}: no ab initio class holds structure (see its report.html); stopping")
    print(f"# ab initio classes holding structure: {starts}; the others are junk")
    clean = out / "abinitio_clean.star"
    step(clean, ["select", "--particles", str(ab / "particles.star"), "--not-junk", "--out", str(clean)])
    c3d = out / "class3d"
    step(c3d / "particles.star", ["classify3d", "--particles", str(clean), "--k", "2", "--diameter", diameter,
                                  "--reference", *[str(ab / f"class_{c:03d}.mrc") for c in starts],
                                  "--max-iter", str(args.classify3d_iter), "--seed", str(args.seed),
                                  "--out", str(c3d), *resumable(c3d)])
    truth = mix / "particles.star"
    summary = {"seed": args.seed, "abinitio_structure_classes": starts,
               "kept": {name: kinds_in(star, truth) for name, star in
                        (("picked", mix / "picked.star"), ("classify2d", kept), ("abinitio", clean))},
               "classes": []}
    found = class_states(c3d / "particles.star", mix / "particles.star", 2)
    for c, (state, share, size) in enumerate(found, 1):
        chosen, run = out / f"class{c}.star", out / f"refine{c}"
        step(chosen, ["select", "--particles", str(c3d / "particles.star"), "--classes", str(c), "--not-junk",
                      "--out", str(chosen)])
        iterations = [] if args.refine_iter is None else ["--max-iter", str(args.refine_iter)]
        step(run / "map.mrc", ["refine", "--particles", str(chosen),
                               "--reference", str(c3d / f"class_00{c}.mrc"), "--diameter", diameter,
                               "--seed", str(args.seed), "--out", str(run),
                               *iterations, *resumable(run)])
        record = {"class": c, "particles": size, "state": state, "share_of_state": share,
                  "kept": kinds_in(chosen, truth)}
        if state > 0:            # the map was made without a reference: align it (and its hand) first
            if not (out / f"class{c}_truth.star").exists():
                truth_of(chosen, mix / "particles.star", out / f"class{c}_truth.star")
            step(run / "evaluation.json", ["evaluate", "--run", str(run),
                                           "--truth", str(out / f"class{c}_truth.star"),
                                           "--truth-map", str(mix / f"truth_00{state}.mrc"), "--allow-flip"])
            record.update(json.loads((run / "evaluation.json").read_text()))
        summary["classes"].append(record)
        print(f"class {c}: {size} particles, {100 * share:.1f}% from state {state}")
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"wrote {out / 'summary.json'}")


if __name__ == "__main__":
    main()
