"""The user docs match the code: generated references are current and documented command
lines parse with the real argument parser."""

from __future__ import annotations

import contextlib
import io
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from cryoalign.cli.main import build_parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
COMMAND_FILES = (ROOT / "README.md", DOCS / "install.md")
CONTROL = {"&&", "||", ";", "|", "&"}


# ----------------------------------------------------------------------------- helpers


def bash_blocks(text: str) -> list[str]:
    """The contents of the ```bash fenced blocks of a Markdown text."""
    blocks, current = [], None
    for line in text.splitlines():
        fence = re.match(r"^\s*```\s*(\S*)\s*$", line)
        if fence and current is None:
            current = [] if fence.group(1) == "bash" else False
        elif fence:
            if current is not False:
                blocks.append("\n".join(current))
            current = None
        elif current not in (None, False):
            current.append(line)
    return blocks


def shell_commands(block: str) -> list[list[str]]:
    """Simple commands of a shell block: continuations joined, comments dropped, split on
    ``&&``, ``||``, ``;``, ``|``."""
    text = re.sub(r"\\\n", " ", block)
    out = []
    for line in text.splitlines():
        lexer = shlex.shlex(line, posix=True, punctuation_chars=True)
        lexer.whitespace_split = True
        lexer.commenters = "#"
        command: list[str] = []
        for token in lexer:
            if token in CONTROL:
                if command:
                    out.append(command)
                command = []
            else:
                command.append(token)
        if command:
            out.append(command)
    return out


def cryoalign_commands(text: str) -> list[list[str]]:
    """Arguments (after ``cryoalign``) of every ``cryoalign ...`` command in ```bash blocks;
    other commands (``pip``, ``python``, ``apt-get``, ...) are skipped."""
    return [cmd[1:] for block in bash_blocks(text) for cmd in shell_commands(block)
            if cmd[0] == "cryoalign"]


def parse_error(argv: list[str]) -> str | None:
    """None if ``build_parser()`` accepts ``argv`` (``--help``/``--version`` included), else
    argparse's message. Parses only: nothing is run."""
    stderr = io.StringIO()
    try:
        with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(io.StringIO()):
            build_parser().parse_args(argv)
    except SystemExit as exit_:
        if exit_.code not in (0, None):
            return stderr.getvalue().strip() or f"exit {exit_.code}"
    return None


def documented_commands() -> list[tuple[str, list[str]]]:
    return [(path.name, argv) for path in COMMAND_FILES if path.is_file()
            for argv in cryoalign_commands(path.read_text(encoding="utf-8"))]


def run_generator(script: str, out: Path) -> str:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + ([env["PYTHONPATH"]]
                                                       if env.get("PYTHONPATH") else []))
    subprocess.run([sys.executable, str(DOCS / script), str(out)], cwd=ROOT, env=env,
                   check=True, capture_output=True, text=True, timeout=300)
    return out.read_text(encoding="utf-8")


# ------------------------------------------------------------------- generated pages


def test_cli_reference_is_current(tmp_path):
    fresh = run_generator("generate_cli_reference.py", tmp_path / "cli.md")
    assert (DOCS / "cli.md").read_text(encoding="utf-8") == fresh, \
        "docs/cli.md is stale: run python docs/generate_cli_reference.py"


def test_api_reference_is_current(tmp_path):
    fresh = run_generator("generate_api_reference.py", tmp_path / "api.md")
    assert (DOCS / "api.md").read_text(encoding="utf-8") == fresh, \
        "docs/api.md is stale: run python docs/generate_api_reference.py"


def test_cli_reference_covers_every_subcommand():
    import argparse

    def names(parser, prefix):
        yield prefix
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    yield from names(sub, f"{prefix} {name}")

    text = (DOCS / "cli.md").read_text(encoding="utf-8")
    commands = list(names(build_parser(), "cryoalign"))
    assert {"cryoalign simulate spa", "cryoalign simulate subtomo", "cryoalign demo"} <= set(commands)
    for command in commands:
        assert f"`{command}`" in text and f"usage: {command} " in text, command


def test_api_reference_covers_public_functions():
    from cryoalign.geometry import rotations
    from cryoalign.io import relion

    text = (DOCS / "api.md").read_text(encoding="utf-8")
    for module in (rotations, relion):
        for name in module.__all__ if hasattr(module, "__all__") else ():
            if callable(getattr(module, name)) and getattr(module, name).__module__ == module.__name__:
                assert f"### `{name}`" in text, name
    for name in ("read_particles", "write_particles", "ParticleSet", "TiltGeometry",
                 "ctf_values", "wedge_mask", "healpix_grid"):
        assert f"### `{name}`" in text, name


def test_api_reference_module_list_is_complete():
    """Every module of the package is documented or deliberately excluded, so a new module
    cannot be left out of docs/api.md silently."""
    import importlib.util
    import pkgutil

    import cryoalign

    spec = importlib.util.spec_from_file_location("generate_api_reference",
                                                  DOCS / "generate_api_reference.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    listed = set(gen.MODULES)
    modules = [m.name for m in pkgutil.walk_packages(cryoalign.__path__, "cryoalign.")
               if not m.ispkg]
    assert modules and listed <= set(modules), sorted(listed - set(modules))
    missing = [m for m in modules if m not in listed
               and not any(m == e or m.startswith(e + ".") for e in gen.EXCLUDED)]
    assert not missing, f"add to MODULES or EXCLUDED in docs/generate_api_reference.py: {missing}"


# -------------------------------------------------------------- documented commands


def test_documents_contain_the_commands_they_should():
    found = documented_commands()
    by_file = {name: [argv for n, argv in found if n == name] for name, _ in found}
    assert ["demo"] in by_file.get("README.md", [])
    heads = {" ".join(argv[:2]) if argv[0] == "simulate" else argv[0]
             for argv in by_file.get("install.md", [])}
    assert {"demo", "simulate spa", "simulate subtomo"} <= heads, heads


@pytest.mark.parametrize("source,argv", documented_commands(),
                         ids=lambda v: " ".join(v) if isinstance(v, list) else v)
def test_documented_command_parses(source, argv):
    assert parse_error(argv) is None, f"{source}: cryoalign {' '.join(argv)}: {parse_error(argv)}"


def test_command_extraction_skips_other_programs_and_joins_lines():
    text = ("text\n```bash\n"
            "python3 -m venv .venv && . .venv/bin/activate && pip install -e \".[test]\" && cryoalign demo\n"
            "python -m pytest -m \"not slow\"\n"
            "cryoalign simulate subtomo --map m.mrc --out t \\\n"
            "    --tilt-range=-60,60   # a comment\n"
            "```\n```text\ncryoalign not-in-a-bash-block\n```\n")
    assert cryoalign_commands(text) == [
        ["demo"], ["simulate", "subtomo", "--map", "m.mrc", "--out", "t", "--tilt-range=-60,60"]]


def test_parse_check_rejects_bad_command_lines():
    good = ["simulate", "spa", "--map", "m.mrc", "--out", "o"]
    assert parse_error(good) is None
    assert parse_error(good + ["--made-up-flag"]) is not None
    assert "unrecognized arguments" in parse_error(good + ["--made-up-flag"])
    assert parse_error(["simulate", "spa", "--map", "m.mrc"]) is not None        # --out required
    assert parse_error(["simulate", "spa", "--out", "o"]) is not None            # a density
    assert parse_error(["simulate", "tomo", "--out", "o"]) is not None           # unknown kind
    assert parse_error(["demo", "--n", "many"]) is not None                      # bad type
    # the documented rule: a value starting with "-" needs the "=" form
    subtomo = ["simulate", "subtomo", "--map", "m.mrc", "--out", "t"]
    assert parse_error(subtomo + ["--tilt-range=-60,60"]) is None
    assert parse_error(subtomo + ["--tilt-range", "-60,60"]) is not None
    # and the same failure comes through the Markdown extraction
    bad = "```bash\ncryoalign simulate spa --map m.mrc --out o --made-up-flag\n```\n"
    (argv,) = cryoalign_commands(bad)
    assert parse_error(argv) is not None


# ------------------------------------------------------------------- architecture.md


def documented_modules(text: str) -> dict[str, int]:
    """The files that docs/architecture.md's Modules section names, as paths under
    ``cryoalign/`` (``geometry/rotations.py``, ``data/``), each with the line naming it.

    A bold heading (``**`geometry`** (layer 0)``, ``**Top level**``) sets the package; a
    bullet names its files in backticks before the colon (``- `a.py`, `b.py`: ...``),
    relative to that package unless they hold a ``/`` (relative to ``cryoalign/`` then)."""
    section = text.split("\n## Modules\n", 1)[1].split("\n## ", 1)[0]
    named: dict[str, int] = {}
    packages: list[str] = []
    for number, line in enumerate(section.splitlines(), 1):
        if line.startswith("**"):
            packages = re.findall(r"\*\*`([a-z_]+)`\*\*", line) if "Top level" not in line else [""]
            continue
        head = re.match(r"- ((?:`[^`]+`(?:, )?)+):", line)
        if not head:
            continue
        for name in re.findall(r"`([^`]+)`", head.group(1)):
            if "/" in name:
                named[name] = number
            else:
                assert len(packages) == 1, f"line {number}: {name} under {packages}: give its folder"
                named[f"{packages[0]}/{name}".lstrip("/")] = number
    return named


def package_modules(package: Path) -> set[str]:
    """Every ``.py`` file under ``package``, as a path relative to it, but a sub-package's
    ``__init__.py`` (its docstring: the page says so once)."""
    return {str(p.relative_to(package)) for p in package.rglob("*.py")
            if p.name != "__init__.py" or p.parent == package}


def test_the_architecture_page_names_every_module_and_only_modules_that_exist():
    package = ROOT / "cryoalign"
    named = documented_modules((DOCS / "architecture.md").read_text(encoding="utf-8"))
    files = package_modules(package)
    missing = sorted(files - set(named))
    gone = sorted(f"{name} (line {line} of the Modules section)" for name, line in named.items()
                  if not (package / name).exists())
    assert not missing, f"docs/architecture.md's Modules section does not name: {missing}"
    assert not gone, f"docs/architecture.md names modules that do not exist: {gone}"


def test_the_module_list_parser_reads_headings_bullets_and_paths():
    text = ("x\n## Modules\n**Top level**\n- `errors.py`: e.\n**`fourier`** (layer 0)\n"
            "- `slicing.py`: `project` (not a module).\n- `a.py`, `b.py`: two.\n"
            "**`density`** (layer 0), **`data`** (layer 0)\n- `density/atomic.py`: maps.\n"
            "- `data/`: the map.\n## Next\n- `other.py`: not in the section.\n")
    assert documented_modules(text) == {"errors.py": 2, "fourier/slicing.py": 4, "fourier/a.py": 5,
                                        "fourier/b.py": 5, "density/atomic.py": 7, "data/": 8}
    with pytest.raises(AssertionError, match="give its folder"):
        documented_modules(text.replace("`density/atomic.py`", "`atomic.py`"))
