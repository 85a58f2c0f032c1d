"""Copies of one image (the same rlnImageName, as `cryoalign expand --sym` writes) share
their noise, so they must sit in one half set: the seeded split keeps them together, and a
given rlnRandomSubset that splits them is refused, naming the file, column and image."""

from __future__ import annotations

import numpy as np
import pytest

from cryoalign.cli.main import main as cli
from cryoalign.errors import InputError
from cryoalign.io.mrc import write_stack
from cryoalign.io.relion import read_particles, write_particles
from cryoalign.reconstruct.pipeline import check_usable, half_subsets, image_copies
from cryoalign.types import CTFParams, ParticleSet


def particle_set(n: int, micrographs: int = 3) -> ParticleSet:
    rng = np.random.default_rng(1)
    return ParticleSet(image_names=tuple(f"{i + 1:06d}@stack.mrcs" for i in range(n)),
                       euler_deg=np.column_stack([rng.uniform(-180, 180, n), rng.uniform(0, 180, n),
                                                  rng.uniform(-180, 180, n)]),
                       origins_angstrom=np.zeros((n, 2)), ctf=CTFParams.constant(n),
                       pixel_size_angstrom=2.0, box_size=16,
                       extra={"rlnMicrographName": np.array([f"m{i % micrographs}.mrc" for i in range(n)],
                                                            dtype=object)})


def copies_in_one_half(names, subsets) -> bool:
    """An independent check: for every name, one half label among its rows."""
    halves: dict[str, set] = {}
    for name, h in zip(names, subsets):
        halves.setdefault(name, set()).add(int(h))
    return all(len(v) == 1 for v in halves.values())


def test_image_copies_reads_numbers_not_strings():
    p = particle_set(3).replace(image_names=("7@a.mrcs", "000007@a.mrcs", "000008@a.mrcs"))
    assert image_copies(p).tolist() == [0, 0, 1]


@pytest.fixture
def expanded(tmp_path):
    """`cryoalign expand --sym D2` of 30 particles written without rlnRandomSubset."""
    write_stack(tmp_path / "stack.mrcs", np.zeros((30, 16, 16), np.float32), 2.0)
    write_particles(tmp_path / "in.star", particle_set(30).replace(root=str(tmp_path)), project=tmp_path)
    assert cli(["expand", "--particles", str(tmp_path / "in.star"), "--sym", "D2",
                "--out", str(tmp_path / "expanded.star")]) == 0
    return tmp_path / "expanded.star"


def test_seeded_split_keeps_every_copy_in_one_half(expanded):
    p = read_particles(expanded)
    assert len(p) == 120 and p.random_subset is None
    for seed in range(5):
        subsets = half_subsets(p, seed)
        assert copies_in_one_half(p.image_names, subsets)
        per_image = subsets[::4]                               # D2: 4 rows per image, in a row
        assert abs(int(np.sum(per_image == 1)) - int(np.sum(per_image == 2))) <= 1
    # a set without copies keeps today's split
    flat = particle_set(30)
    assert image_copies(flat).tolist() == list(range(30))


def test_given_subsets_that_split_an_image_are_refused(expanded, tmp_path):
    p = read_particles(expanded)
    dealt = np.arange(len(p)) % 2 + 1                           # what a row-wise split does
    with pytest.raises(InputError, match=r"expanded.star: column rlnRandomSubset.*000001@"):
        check_usable(p.replace(random_subset=dealt), 0, True, str(expanded))
    write_particles(tmp_path / "dealt.star", p.replace(random_subset=dealt))
    assert cli(["reconstruct", "--particles", str(tmp_path / "dealt.star"), "--out",
                str(tmp_path / "r.mrc")]) == 2
    # each image's copies in one half: accepted as given
    whole = np.repeat(np.arange(30) % 2 + 1, 4)
    np.testing.assert_array_equal(check_usable(p.replace(random_subset=whole), 0, True), whole)
