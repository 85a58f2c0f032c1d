"""Post-processing: phase randomisation, the mask-corrected FSC, the B-factor, local
resolution, the `mask` and `postprocess` commands, and both against RELION 3.1's
`relion_postprocess` on the same inputs."""

from __future__ import annotations

import hashlib
import json
import subprocess

import mrcfile
import numpy as np
import pytest

from cryoalign.cli.main import main as cli
from cryoalign.fourier.filters import lowpass, soft_sphere_mask
from cryoalign.fourier.frequencies import radial_frequency
from cryoalign.fourier.transforms import irfft_centered, rfft_centered
from cryoalign.io.fsc_table import read_fsc_csv
from cryoalign.io.mrc import read_map, write_map
from cryoalign.io.star import read_star
from cryoalign.validate.band_local_resolution import band_local_resolution
from cryoalign.validate.fsc import fsc
from cryoalign.validate.local_resolution import local_resolution
from cryoalign.validate.mask_correction import mask_corrected_fsc, randomise_phases_beyond
from cryoalign.validate.sharpening import sharpen


def blurred(volume: np.ndarray, pixel: float, bfactor: float) -> np.ndarray:
    """``volume`` with its amplitudes multiplied by ``exp(-B s^2 / 4)``."""
    s = radial_frequency(volume.shape) / pixel
    return irfft_centered(
        rfft_centered(np.asarray(volume, np.float64), 3) * np.exp(-0.25 * bfactor * s**2), volume.shape
    )


def noisy_halves(signal: np.ndarray, noise: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Two half maps: ``signal`` plus independent white noise of ``noise`` x its std."""
    rng = np.random.default_rng(seed)
    sigma = noise * signal.std()
    return tuple(signal + sigma * rng.standard_normal(signal.shape) for _ in range(2))


def postprocess_cli(half1, half2, mask, out, *extra: str) -> int:
    """``cryoalign -q postprocess`` on these paths; its exit status."""
    return cli(["-q", "postprocess", "--half1", str(half1), "--half2", str(half2), "--mask", str(mask),
                "--out", str(out), *extra])


def test_phase_randomisation_keeps_amplitudes_and_decorrelates_only_beyond_the_shell(cftr_map):
    volume, pixel = cftr_map
    shuffled = randomise_phases_beyond(volume, 10, np.random.default_rng(1))
    a, b = np.fft.rfftn(volume.astype(np.float64)), np.fft.rfftn(shuffled)  # an independent FFT
    radius = radial_frequency(volume.shape) * volume.shape[0]
    inside = radius < 9.5
    np.testing.assert_allclose(b[inside], a[inside], rtol=1e-6, atol=1e-6 * np.abs(a).max())
    np.testing.assert_allclose(np.abs(b[~inside]), np.abs(a[~inside]), rtol=1e-5, atol=1e-6 * np.abs(a).max())
    curve = fsc(volume, shuffled, pixel).values
    assert np.all(curve[:10] > 0.999) and np.abs(curve[12:]).max() < 0.2


def test_the_correction_removes_what_a_tight_hard_mask_adds(cftr_map):
    """Signal to 20 Å only, independent noise: beyond 20 Å nothing correlates. A hard mask
    at the density's own edge makes the masked FSC stay high past 20 Å; the corrected one
    falls where the loosely masked one does."""
    volume, pixel = cftr_map
    signal = lowpass(volume, 20.0, pixel)
    h1, h2 = noisy_halves(signal, 0.3, seed=2)
    tight = (signal > 0.5 * signal.max()).astype(np.float32)
    loose = soft_sphere_mask(volume.shape[0], 28.0, 4.0)
    rng = np.random.default_rng(0)
    with_tight, with_loose = (mask_corrected_fsc(h1, h2, m, pixel, rng) for m in (tight, loose))
    shells = np.arange(len(with_tight.masked.values))
    beyond = shells >= int(volume.shape[0] * pixel / 16.0)  # past 16 Å
    assert with_tight.masked.values[beyond].mean() > 0.3  # the mask's own correlation
    assert np.abs(with_tight.corrected.values[beyond]).mean() < 0.05
    shell = 1.0 / (volume.shape[0] * pixel)
    tight_res, loose_res = (1 / c.corrected.resolution_angstrom(0.143) for c in (with_tight, with_loose))
    assert abs(tight_res - loose_res) <= shell
    assert 1 / with_tight.masked.resolution_angstrom(0.143) > loose_res + 3 * shell


def test_the_fitted_bfactor_is_the_one_the_map_was_blurred_with(cftr_map):
    volume, pixel = cftr_map
    rng = np.random.default_rng(4)
    flat = irfft_centered(np.exp(2j * np.pi * rng.random(rfft_centered(volume, 3).shape)), volume.shape)
    for bfactor in (60.0, 150.0):
        sharpened = sharpen(
            blurred(flat, pixel, bfactor), np.ones(volume.shape[0] // 2 + 1), pixel, 2 * pixel
        )
        assert sharpened.fit is not None and sharpened.fit.r_squared > 0.99
        assert sharpened.bfactor == pytest.approx(-bfactor, abs=2.0)
        slope = np.polyfit(sharpened.s2_per_angstrom2[4:-1], sharpened.guinier_sharpened[4:-1], 1)[0]
        assert abs(slope) < 1.0  # flat after sharpening (B/4 was 15-38)


def domain_halves(cftr_map):
    """Half maps of the CFTR map with the part below z = 30 px low-passed to 15 Å (the rest
    sharp to Nyquist, 6 Å), independent noise, a mask, and the z index of every voxel."""
    volume, pixel = cftr_map
    box = volume.shape[0]
    z = np.arange(box)[:, None, None] * np.ones((1, box, box))
    h1, h2 = noisy_halves(np.where(z < 30, lowpass(volume, 15.0, pixel), volume), 0.5, seed=5)
    mask = (lowpass(volume, 15.0, pixel) > 0.2 * volume.max()).astype(np.float32)
    return h1, h2, mask, z


def test_local_resolution_tells_a_blurred_domain_from_a_sharp_one(cftr_map):
    """With RELION's window (25 Å sampling): the sharp part at Nyquist, the blurred domain
    clearly worse (not 15 Å: the 37.5-Å window spreads its signal by 3-4 shells)."""
    h1, h2, mask, z = domain_halves(cftr_map)
    local = local_resolution(h1, h2, cftr_map[1], np.random.default_rng(0), mask)
    inside = mask > 0.5
    assert np.median(local.volume[inside & (z < 20)]) > 8.0
    assert np.median(local.volume[inside & (z > 40)]) < 6.2
    assert np.all(np.isfinite(local.volume)) and local.volume.min() >= 0


def test_band_local_resolution_reads_a_blurred_domain_near_its_own_resolution(cftr_map):
    """The default estimator: the 15-Å domain at 12-18 Å away from its boundary (where the
    windowed FSC reads 8-12 Å), the sharp part at Nyquist (6 Å)."""
    h1, h2, mask, z = domain_halves(cftr_map)
    pixel = cftr_map[1]
    global_resolution = fsc(h1, h2, pixel, mask).resolution_angstrom(0.143)
    local = band_local_resolution(h1, h2, pixel, mask, global_resolution).volume
    inside = mask > 0.5
    assert 12.0 <= np.median(local[inside & (z < 20)]) <= 18.0
    assert np.median(local[inside & (z > 40)]) < 6.5
    assert np.all(np.isfinite(local)) and local.min() >= 2 * pixel and local.max() <= 50.0


@pytest.mark.parametrize("bfactor", [300.0, 800.0])
def test_band_local_resolution_of_a_uniform_map_is_its_global_resolution(cftr_map, bfactor):
    """A map blurred everywhere by the same B-factor, with white noise: the median inside
    the mask within one shell of the FSC's 0.143 resolution (validate.fsc, unmasked: the
    hard mask's FSC would run to Nyquist)."""
    volume, pixel = cftr_map
    h1, h2 = noisy_halves(blurred(volume, pixel, bfactor), 0.5, seed=8)
    mask = (lowpass(volume, 15.0, pixel) > 0.2 * volume.max()).astype(np.float32)
    global_resolution = fsc(h1, h2, pixel).resolution_angstrom(0.143)
    assert 8.0 < global_resolution < 25.0                   # short of Nyquist, longer than the mask
    local = band_local_resolution(h1, h2, pixel, mask, global_resolution).volume
    length = volume.shape[0] * pixel                        # shell i is at length / i Å
    assert abs(length / np.median(local[mask > 0.5]) - length / global_resolution) < 1.0


@pytest.mark.relion
def test_local_resolution_agrees_with_relion_locres(tmp_path, cftr_map):
    h1, h2, mask, z = domain_halves(cftr_map)
    pixel = cftr_map[1]
    for name, volume in (("h1", h1), ("h2", h2), ("mask", mask)):
        write_map(tmp_path / f"{name}.mrc", volume, pixel)
    (tmp_path / "relion").mkdir()
    subprocess.run(["relion_postprocess", "--i", "h1.mrc", "--i2", "h2.mrc", "--mask", "mask.mrc", "--locres",
                    "--angpix", str(pixel), "--o", "relion/postprocess"], check=True, capture_output=True,
                   cwd=tmp_path)
    theirs = read_map(tmp_path / "relion" / "postprocess_locres.mrc")[0]
    ours = local_resolution(h1, h2, pixel, np.random.default_rng(0), mask).volume
    inside = mask > 0.5
    for part in (inside & (z < 20), inside & (z > 40)):
        assert abs(np.median(ours[part]) - np.median(theirs[part])) < 1.0


def _halves_on_disk(tmp_path, cftr_map, noise=2.0):
    volume, pixel = cftr_map
    h1, h2 = noisy_halves(blurred(volume, pixel, 100.0), noise, seed=6)
    for i, h in ((1, h1), (2, h2)):
        write_map(tmp_path / f"h{i}.mrc", h, pixel)
    write_map(tmp_path / "sphere.mrc", soft_sphere_mask(volume.shape[0], 27.0), pixel)
    write_map(tmp_path / "map.mrc", 0.5 * (h1 + h2), pixel)
    return pixel


def test_mask_and_postprocess_commands_write_what_a_user_publishes_from(reconstructed_halves):
    d = reconstructed_halves
    out = d / "post"
    halves = [d / f"rec_half{h}.mrc" for h in (1, 2)]
    assert postprocess_cli(*halves, d / "mask.mrc", out, "--local-resolution") == 0
    summary = json.loads((out / "postprocess.json").read_text())
    pixel = summary["pixel_size_angstrom"]
    curves = read_fsc_csv(out / "fsc.csv")
    assert set(curves) == {"corrected", "unmasked", "masked", "phase randomised masked"}
    assert summary["resolution_angstrom"] == pytest.approx(
        curves["corrected"].resolution_angstrom(0.143), rel=1e-4
    )
    assert 2 * pixel < summary["resolution_angstrom"] < 20  # crosses inside the band
    assert summary["mask_sha256"] == hashlib.sha256((d / "mask.mrc").read_bytes()).hexdigest()
    assert summary["bfactor"] < 0 and summary["bfactor_fitted"]
    local = summary["local_resolution"]
    # the default method; at the true poses the map's core reaches Nyquist and its rim does
    # not (both methods read a median 0.9-1.7 Å coarser than the global 6.3 Å)
    assert local["method"] == "band"
    assert 0.0 <= local["median_angstrom"] - summary["resolution_angstrom"] < 1.5
    for name in ("postprocess.mrc", "postprocess_masked.mrc", "local_resolution.mrc"):
        assert mrcfile.validate(str(out / name), print_file=open("/dev/null", "w")), name
        assert read_map(out / name)[1] == pytest.approx(pixel)
    page = (out / "report.html").read_text()
    for name in ("fsc.png", "guinier.png", "central_slices.png", "local_resolution.png"):
        assert (out / name).stat().st_size > 0 and f'src="{name}"' in page
    sharpened = read_map(out / "postprocess.mrc")[0]
    # low-passed at the resolution: nothing beyond it but the 1-shell cosine edge
    spectrum = np.abs(rfft_centered(sharpened, 3))
    radius = radial_frequency(sharpened.shape) / pixel
    edge = 1 / summary["resolution_angstrom"] + 1.5 / (sharpened.shape[0] * pixel)
    assert spectrum[radius > edge].max() < 1e-4 * spectrum.max()


def test_postprocess_refuses_bad_input_by_name(tmp_path, cftr_map, capsys):
    pixel = _halves_on_disk(tmp_path, cftr_map)
    write_map(tmp_path / "small.mrc", np.zeros((32, 32, 32), np.float32), pixel)
    write_map(tmp_path / "neg.mrc", -np.ones((64, 64, 64), np.float32), pixel)
    base = ["postprocess", "--half1", str(tmp_path / "h1.mrc"), "--out", str(tmp_path / "o")]
    cases = (
        (["--half2", str(tmp_path / "small.mrc"), "--mask", str(tmp_path / "sphere.mrc")], "small.mrc: box"),
        (["--half2", str(tmp_path / "h2.mrc"), "--mask", str(tmp_path / "neg.mrc")], "neg.mrc: values"),
        (["--half2", str(tmp_path / "h1.mrc"), "--mask", str(tmp_path / "sphere.mrc")], "independently"),
    )
    for extra, message in cases:
        assert cli(base + extra) == 2
        assert message in capsys.readouterr().err
    assert cli(["mask", "--map", str(tmp_path / "map.mrc"), "--out", str(tmp_path / "m.mrc"),
                "--threshold", "1e9"]) == 2
    assert "threshold 1e+09" in capsys.readouterr().err and not (tmp_path / "m.mrc").exists()


@pytest.fixture(scope="module")
def reconstructed_halves(small_spa_dataset, tmp_path_factory):
    """Unfiltered half maps as a refinement makes them: 600 simulated particles (64 px,
    3 Å/px, SNR 0.05, CTF) reconstructed at their true poses without the Wiener filter; a
    mask made from their average by `cryoalign mask --auto`."""
    sim = small_spa_dataset(n=600, snr=0.05, seed=11, max_shift_px=2.0, box=64) / "sim"
    out = tmp_path_factory.mktemp("rec")
    assert cli(["-q", "reconstruct", "--particles", str(sim / "particles.star"), "--out",
                str(out / "rec.mrc"), "--no-wiener", "--threads", "2"]) == 0
    assert cli(["mask", "--map", str(out / "rec.mrc"), "--out", str(out / "mask.mrc"), "--auto"]) == 0
    return out


@pytest.mark.relion
def test_postprocess_agrees_with_relion_postprocess(reconstructed_halves):
    """The same half maps and mask to both: corrected FSC within 0.02 RMS over the shells,
    the 0.143 resolution within 1.5 shells, the B-factor within our seeds' spread (+-10 Å^2),
    and RELION reads our postprocess.star."""
    d = reconstructed_halves
    halves = [str(d / f"rec_half{h}.mrc") for h in (1, 2)]
    assert postprocess_cli(*halves, d / "mask.mrc", d / "ours") == 0
    (d / "relion").mkdir()
    subprocess.run(["relion_postprocess", "--i", halves[0], "--i2", halves[1], "--mask", str(d / "mask.mrc"),
                    "--auto_bfac", "--o", str(d / "relion" / "postprocess")], check=True, capture_output=True,
                   cwd=d)
    theirs = read_star(d / "relion" / "postprocess.star")
    ours = json.loads((d / "ours" / "postprocess.json").read_text())
    corrected = read_fsc_csv(d / "ours" / "fsc.csv")["corrected"].values
    relion_fsc = theirs["fsc"]["rlnFourierShellCorrelationCorrected"].to_numpy(float)
    assert np.sqrt(np.mean((corrected - relion_fsc) ** 2)) < 0.02
    length = ours["box_size"] * ours["pixel_size_angstrom"]  # Å: shell i is at length / i
    general = theirs["general"]
    # RELION reports the last whole shell above 0.143, ours interpolates between shells (up to
    # one shell apart by that alone), and each randomises its own phases (the corrected FSCs
    # differ by about 0.02 where the masked FSCs agree): 1.5 shells
    assert abs(length / ours["resolution_angstrom"] - length / float(general["rlnFinalResolution"][0])) <= 1.5
    # RELION's own rule (the last whole shell above 0.143) on our FSC: within the phases' 1 shell
    assert ours["fsc_used"] == "corrected"
    assert abs(length / ours["relion_final_resolution_angstrom"]
               - length / float(general["rlnFinalResolution"][0])) <= 1.0 + 1e-3   # 6 digits written
    # the fitted B depends on the random phases through the FSC weighting (here about +-25 A^2
    # from seed to seed): RELION's must lie within the spread of three of our seeds, +-10 A^2
    spread = [ours["bfactor"]]
    for seed in (1, 2):
        assert postprocess_cli(*halves, d / "mask.mrc", d / f"ours_seed{seed}", "--seed", str(seed)) == 0
        spread.append(json.loads((d / f"ours_seed{seed}" / "postprocess.json").read_text())["bfactor"])
    assert min(spread) - 10 <= float(general["rlnBfactorUsedForSharpening"][0]) <= max(spread) + 10
    printed = subprocess.run(["relion_star_printtable", str(d / "ours" / "postprocess.star"), "data_general",
                              "rlnFinalResolution"], check=True, capture_output=True, text=True)
    assert float(printed.stdout.split()[0]) == pytest.approx(ours["resolution_angstrom"], rel=1e-6)


def test_a_map_too_coarse_for_the_bfactor_fit_is_weighted_not_sharpened(tmp_path, cftr_map):
    """Signal to 20 Å only: no shell between 10 Å and Nyquist for the fit. The run still
    gives its FSCs and resolution, with B = 0 and the reason in postprocess.json."""
    volume, pixel = cftr_map
    h1, h2 = noisy_halves(lowpass(volume, 20.0, pixel), 0.3, seed=7)
    for name, v in (("h1", h1), ("h2", h2), ("mask", soft_sphere_mask(volume.shape[0], 27.0))):
        write_map(tmp_path / f"{name}.mrc", v, pixel)
    names = [tmp_path / f"{name}.mrc" for name in ("h1", "h2", "mask")]
    assert postprocess_cli(*names, tmp_path / "o") == 0
    summary = json.loads((tmp_path / "o" / "postprocess.json").read_text())
    assert summary["bfactor"] == 0.0 and not summary["bfactor_fitted"] and "B = 0" in summary["bfactor_note"]
    assert 15.0 < summary["resolution_angstrom"] < 25.0


def test_the_mtf_divides_each_frequency_by_its_own_value(reconstructed_halves, tmp_path):
    """An MTF falling linearly from 1 to 0.4 at the detector's Nyquist, given on movies of
    half the maps' pixel (``--mtf-angpix``): at a fixed B-factor the sharpened map's Fourier
    coefficients are the plain run's divided by the MTF at their own frequency, 1/Å x the
    detector pixel (computed here with numpy's FFT frequencies); the resolution does not
    change. A constant MTF could not tell a frequency axis in 1/pixel of the map, or one
    without the detector pixel, from the right one. An MTF table with a zero is refused."""
    import pandas as pd

    from cryoalign.io.star import write_star
    d = reconstructed_halves
    halves, mask = [d / f"rec_half{h}.mrc" for h in (1, 2)], d / "mask.mrc"
    detector_pixel = 1.5                                              # the maps' 3 Å is binned by 2
    table = np.linspace(0, 0.5, 11)                                   # 1/detector pixel
    write_star(tmp_path / "mtf.star", {"": pd.DataFrame({"rlnResolutionInversePixel": table,
                                                          "rlnMtfValue": 1 - 1.2 * table})})
    fixed = ["--bfactor", "-50"]
    assert postprocess_cli(*halves, mask, tmp_path / "plain", *fixed) == 0
    assert postprocess_cli(*halves, mask, tmp_path / "mtf", *fixed, "--mtf", str(tmp_path / "mtf.star"),
                           "--mtf-angpix", str(detector_pixel)) == 0
    plain, divided = (json.loads((tmp_path / f / "postprocess.json").read_text()) for f in ("plain", "mtf"))
    assert divided["resolution_angstrom"] == plain["resolution_angstrom"] and "mtf" in divided["inputs"]
    a, pixel = read_map(tmp_path / "plain" / "postprocess.mrc")
    b = read_map(tmp_path / "mtf" / "postprocess.mrc")[0]
    fa, fb = np.fft.rfftn(a.astype(np.float64)), np.fft.rfftn(b.astype(np.float64))
    n = a.shape[0]
    k = np.fft.fftfreq(n)
    s = np.sqrt(k[:, None, None] ** 2 + k[None, :, None] ** 2
                + np.fft.rfftfreq(n)[None, None, :] ** 2) / pixel    # 1/Å
    expected = 1.0 / np.interp(s * detector_pixel, table, 1 - 1.2 * table)
    strong = (np.abs(fa) > 1e-3 * np.abs(fa).max()) & (s > 0) & (s < 0.8 / plain["resolution_angstrom"])
    assert strong.sum() > 1000 and (s[strong] * detector_pixel).max() > 0.1   # MTF 0.88 and below
    np.testing.assert_allclose(np.abs(fb[strong] / fa[strong]), expected[strong], rtol=2e-3)
    write_star(tmp_path / "bad.star", {"": pd.DataFrame({"rlnResolutionInversePixel": [0.0, 0.5],
                                                          "rlnMtfValue": [1.0, 0.0]})})
    assert postprocess_cli(*halves, mask, tmp_path / "bad", "--mtf", str(tmp_path / "bad.star")) == 2


def test_where_the_mask_misses_the_density_the_unmasked_fsc_is_used_as_relion_does(tmp_path, cftr_map,
                                                                                   capsys):
    """A mask in a corner of the box, away from the particle: the corrected masked FSC
    falls below 0.143 long before the unmasked one. ``relion_postprocess`` (3.1) then warns
    and takes the unmasked FSC for rlnFinalResolution, unless given --force_mask; so does
    ``postprocess``, printing both figures. Each figure is checked against the FSC of the
    half maps computed here (the unmasked one, shell by shell)."""
    pixel = _halves_on_disk(tmp_path, cftr_map)
    volume = cftr_map[0]
    corner = np.roll(soft_sphere_mask(volume.shape[0], 10.0, 3.0), (20, 20, 20), axis=(0, 1, 2))
    assert np.sum(corner * np.abs(volume)) < 1e-6 * np.abs(volume).sum()      # no density inside
    write_map(tmp_path / "corner.mrc", corner, pixel)
    h1, h2 = read_map(tmp_path / "h1.mrc")[0], read_map(tmp_path / "h2.mrc")[0]
    unmasked = fsc(h1, h2, pixel)
    below = int(np.nonzero(unmasked.values[1:] < 0.143)[0][0])            # last shell above 0.143
    box = volume.shape[0] * pixel
    names = [tmp_path / n for n in ("h1.mrc", "h2.mrc", "corner.mrc")]
    capsys.readouterr()
    assert postprocess_cli(*names, tmp_path / "default") == 0
    printed = capsys.readouterr().out
    default = json.loads((tmp_path / "default" / "postprocess.json").read_text())
    assert default["fsc_used"] == "unmasked"
    assert default["resolution_angstrom"] == pytest.approx(unmasked.resolution_angstrom(0.143), rel=1e-6)
    assert default["relion_final_resolution_angstrom"] == pytest.approx(box / below, rel=1e-9)
    assert default["corrected_resolution_angstrom"] > 2 * default["unmasked_resolution_angstrom"]
    assert "unmasked FSC 0.143: it reaches further" in printed, printed
    assert f"corrected masked {default['corrected_resolution_angstrom']:.2f} Å" in printed, printed
    assert postprocess_cli(*names, tmp_path / "forced", "--force-mask") == 0
    forced = json.loads((tmp_path / "forced" / "postprocess.json").read_text())
    assert forced["fsc_used"] == "corrected"
    assert forced["resolution_angstrom"] == pytest.approx(forced["corrected_resolution_angstrom"], rel=1e-9)
    assert forced["resolution_angstrom"] > 2 * unmasked.resolution_angstrom(0.143)
    page = (tmp_path / "forced" / "report.html").read_text()
    assert "RELION&#x27;s rlnFinalResolution rule" in page or "RELION's rlnFinalResolution rule" in page
