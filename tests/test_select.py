"""cryoalign select: class, probability and junk criteria (combined), duplicate picks
removed as relion_star_handler --remove_duplicates measures them."""

from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest

from cryoalign.cli.main import main as cli
from cryoalign.errors import InputError
from cryoalign.io.relion import read_particles, write_particles
from cryoalign.runs.select_run import SelectionRule, duplicate_keep, run_select, select_particles
from cryoalign.simulate.particles2d import SPAConfig, random_particle_set

PIXEL = 1.5


def _particles(rng, n=40, **extra):
    p = random_particle_set(SPAConfig(n_particles=n, snr=None), 32, PIXEL, rng)
    return p.replace(extra=extra)


def _scored(rng, n=40):
    return _particles(rng, n, rlnClassNumber=rng.integers(1, 5, n),
                      rlnCryoalignClassPosterior=rng.random(n),
                      rlnMaxValueProbDistribution=rng.random(n),
                      rlnCryoalignJunk=(rng.random(n) < 0.2).astype(int),
                      rlnGroupNumber=np.arange(n) % 3)


def test_criteria_combine_and_the_star_keeps_its_other_columns(tmp_path, rng):
    p = _scored(rng)
    write_particles(tmp_path / "in.star", p)
    selection = run_select(tmp_path / "in.star", tmp_path / "out.star",
                           SelectionRule(classes=(1, 3), min_probability=0.3, not_junk=True))
    e = p.extra
    expected = (np.isin(e["rlnClassNumber"], [1, 3]) & (e["rlnCryoalignClassPosterior"] >= 0.3)
                & (e["rlnCryoalignJunk"] == 0))
    np.testing.assert_array_equal(selection.keep, expected)
    assert selection.probability_column == "rlnCryoalignClassPosterior"
    assert selection.failed["junk"] == int(np.sum(e["rlnCryoalignJunk"] == 1))
    out = read_particles(tmp_path / "out.star")
    original = read_particles(tmp_path / "in.star")
    assert out.image_names == tuple(np.asarray(original.image_names)[expected])
    np.testing.assert_array_equal(out.extra["rlnGroupNumber"], e["rlnGroupNumber"][expected])
    np.testing.assert_allclose(out.euler_deg, original.euler_deg[expected])
    assert out.optics == original.optics


def test_probability_falls_back_to_relions_column(rng):
    p = _particles(rng, rlnMaxValueProbDistribution=np.linspace(0, 1, 40))
    selection = select_particles(p, SelectionRule(min_probability=0.5))
    assert selection.probability_column == "rlnMaxValueProbDistribution"
    assert selection.keep.sum() == np.sum(np.linspace(0, 1, 40) >= 0.5)


def test_missing_columns_are_named_with_the_file(rng):
    p = _particles(rng, rlnClassNumber=np.ones(40, int))
    with pytest.raises(InputError, match=r"in\.star: column rlnCryoalignJunk: not found"):
        select_particles(p, SelectionRule(not_junk=True), "in.star")
    with pytest.raises(InputError, match="rlnCryoalignClassPosterior / rlnMaxValueProbDistribution"):
        select_particles(p, SelectionRule(min_probability=0.5), "in.star")
    with pytest.raises(InputError, match="column rlnMicrographName"):
        select_particles(p, SelectionRule(remove_duplicates_angstrom=10.0), "in.star")
    with pytest.raises(InputError, match="expected a criterion"):
        SelectionRule()


def _greedy(groups, positions, distance, preference):
    """Non-maximum suppression written out: best first, kept unless a kept one is near."""
    kept: list[int] = []
    for i in sorted(range(len(groups)), key=lambda i: (-preference[i], i)):
        if all(groups[i] != groups[j] or np.linalg.norm(positions[i] - positions[j]) > distance
               for j in kept):
            kept.append(i)
    return np.isin(np.arange(len(groups)), kept)


def test_duplicates_kept_by_preference_and_in_chains(rng):
    groups = np.array(["a"] * 3 + ["b"] * 3)
    positions = np.array([[0, 0], [8, 0], [16, 0], [0, 0], [5, 0], [40, 0]], float)
    # a chain a0 - a1 - a2 (each 8 from the next, 16 end to end): the ends stay
    np.testing.assert_array_equal(duplicate_keep(groups, positions, 10.0),
                                  [True, False, True, True, False, True])
    # the best of a pair stays, whatever its row
    np.testing.assert_array_equal(duplicate_keep(groups, positions, 10.0, np.array([0, 1, 0, 0, 1, 0])),
                                  [False, True, False, False, True, True])
    for _ in range(10):
        g = rng.integers(0, 3, 80).astype(str)
        x = rng.uniform(0, 100, (80, 2))
        pref = rng.integers(0, 4, 80).astype(float)
        np.testing.assert_array_equal(duplicate_keep(g, x, 12.0, pref), _greedy(g, x, 12.0, pref))


def _picks(rng, n_clusters=30, distance=60.0):
    """Clusters of 1-3 mutual duplicates on 3 micrographs, far apart; origins that move a
    pick within (or out of) its cluster."""
    names, xy, origins = [], [], []
    for c in range(n_clusters):
        centre = np.array([(c % 10) * 4 * distance, (c // 10) * 4 * distance]) / PIXEL + 100
        for _ in range(rng.integers(1, 4)):
            origin = rng.uniform(-0.2, 0.2, 2) * distance            # Å
            offset = rng.uniform(-0.1, 0.1, 2) * distance            # Å, after the origin
            xy.append(centre + (offset + origin) / PIXEL)
            origins.append(origin)
            names.append(f"mics/mic{c % 3}.mrc")
    n = len(names)
    p = random_particle_set(SPAConfig(n_particles=n, snr=None), 32, PIXEL, rng)
    xy = np.array(xy)
    # one pair whose coordinates coincide but whose origins are 3 x distance apart: no duplicates
    xy = np.vstack([xy, [[5000.0, 5000.0]] * 2])
    origins = np.vstack([origins, [[0.0, 0.0], [3 * distance, 0.0]]])
    names += ["mics/mic0.mrc"] * 2
    p = random_particle_set(SPAConfig(n_particles=n + 2, snr=None), 32, PIXEL, rng)
    return p.replace(origins_angstrom=origins,
                     extra={"rlnMicrographName": np.array(names), "rlnCoordinateX": xy[:, 0],
                            "rlnCoordinateY": xy[:, 1]})


def test_duplicates_measured_with_the_origins(tmp_path, rng):
    p = _picks(rng)
    selection = select_particles(p, SelectionRule(remove_duplicates_angstrom=60.0))
    clusters = len({(n, round(x / 240), round(y / 240)) for n, x, y in
                    zip(p.extra["rlnMicrographName"][:-2], p.extra["rlnCoordinateX"][:-2] * PIXEL,
                        p.extra["rlnCoordinateY"][:-2] * PIXEL)})
    assert selection.keep[:-2].sum() == clusters and selection.keep[-2:].all()
    write_particles(tmp_path / "p.star", p)
    assert cli(["select", "--particles", str(tmp_path / "p.star"), "--remove-duplicates", "60",
                "--out", str(tmp_path / "d.star")]) == 0
    assert len(read_particles(tmp_path / "d.star")) == selection.keep.sum()


@pytest.mark.relion
@pytest.mark.skipif(shutil.which("relion_star_handler") is None, reason="relion_star_handler not on PATH")
def test_remove_duplicates_agrees_with_relion_star_handler(tmp_path, rng):
    """RELION drops each pick that has a later one within the distance (it keeps the last of
    mutual duplicates); ours keeps the first: RELION on the reversed table keeps the same picks."""
    p = _picks(rng)
    reversed_ = p.take(np.arange(len(p))[::-1])
    write_particles(tmp_path / "reversed.star", reversed_, project=tmp_path)
    subprocess.run(["relion_star_handler", "--i", "reversed.star", "--o", "relion.star",
                    "--remove_duplicates", "60"], cwd=tmp_path, check=True, capture_output=True)
    relion = read_particles(tmp_path / "relion.star")
    ours = select_particles(p, SelectionRule(remove_duplicates_angstrom=60.0))
    def numbers(names):                        # the image numbers: the paths are resolved anew
        return sorted(name.split("@")[0] for name in names)
    assert numbers(relion.image_names) == numbers(np.asarray(p.image_names)[ours.keep])
    assert len(relion) < len(p)
