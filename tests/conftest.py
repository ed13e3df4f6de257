"""Shared test configuration: x64 on, strict dtype promotion, shared fixtures (the Khronos glTF
validator among them)."""

import os
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")

import contextlib
import tempfile

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

#: One persistent compilation cache for the whole suite: every xdist worker, the command-line
#: runs inside the tests (``WILTFIT_CACHE_DIR``) and the notebook kernels. A fit solver compiled
#: by one of them is loaded by the others (JAX keys each entry by program, version and flags, so
#: entries of other code versions are never used).
JAX_CACHE = Path(tempfile.gettempdir()) / "wiltfit-test-jax-cache"
os.environ["WILTFIT_CACHE_DIR"] = str(JAX_CACHE)
jax.config.update("jax_compilation_cache_dir", str(JAX_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

import pytest

REPO = Path(__file__).resolve().parent.parent
PHOTOS = REPO / "tests" / "data" / "photos"


@pytest.fixture
def rng():
    import numpy as np

    return np.random.default_rng(1234)


def gltf_frame(vertices_cm):
    """wiltfit's (cm, +Z up) points where glTF (metres, +Y up) has them: x, z, -y over 100."""
    import numpy as np

    v = np.asarray(vertices_cm, dtype=float)
    return np.column_stack([v[:, 0], v[:, 2], -v[:, 1]]) / 100.0


@contextlib.contextmanager
def capturing_fits():
    """A context in which ``wiltfit.fit.fit_photo`` keeps every ``(template, result)`` it returns
    in the list it yields (the command line looks ``fit_photo`` up when it runs)."""
    import wiltfit.fit

    real = wiltfit.fit.fit_photo
    seen = []

    def fit_photo(photo, *, template, **kw):
        res = real(photo, template=template, **kw)
        seen.append((template, res))
        return res

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(wiltfit.fit, "fit_photo", fit_photo)
        yield seen


# ----------------------------------------------------------------------------- glTF validation
#: The Khronos glTF validator (npm package), pinned; installed once into a cache folder that every
#: session and xdist worker shares (``$WILTFIT_GLTF_VALIDATOR_DIR`` to put it elsewhere).
GLTF_VALIDATOR_VERSION = "2.0.0-dev.3.10"
GLTF_VALIDATOR_DIR = Path(
    os.environ.get("WILTFIT_GLTF_VALIDATOR_DIR")
    or Path(tempfile.gettempdir()) / f"wiltfit-test-gltf-validator-{GLTF_VALIDATOR_VERSION}"
)
GLTF_VALIDATE_SCRIPT = REPO / "tests" / "gltf_validate.mjs"


def _gltf_validator_installed(prefix: Path) -> bool:
    import json

    manifest = prefix / "node_modules" / "gltf-validator" / "package.json"
    try:
        return json.loads(manifest.read_text())["version"] == GLTF_VALIDATOR_VERSION
    except (OSError, ValueError, KeyError):
        return False


def _install_gltf_validator(prefix: Path) -> None:
    """``npm install`` the pinned validator into a fresh folder beside ``prefix``, then rename it
    into place: concurrent sessions and workers never see half an installation."""
    import shutil
    import subprocess

    prefix.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{prefix.name}.", dir=prefix.parent))
    try:
        cmd = [shutil.which("npm"), "install", "--prefix", str(tmp), "--no-save", "--no-audit",
               "--no-fund", "--loglevel=error", f"gltf-validator@{GLTF_VALIDATOR_VERSION}"]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if r.returncode != 0 or not _gltf_validator_installed(tmp):
            tail = (r.stderr or r.stdout).strip().splitlines()[-3:]
            pytest.fail(f"npm could not install gltf-validator@{GLTF_VALIDATOR_VERSION}: {' / '.join(tail)}")
        if _gltf_validator_installed(prefix):
            return  # another worker got there first
        if prefix.exists():
            shutil.rmtree(prefix)
        try:
            os.rename(tmp, prefix)
        except OSError:
            if not _gltf_validator_installed(prefix):
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@pytest.fixture(scope="session")
def validate_gltf():
    """``validate_gltf(*paths)`` runs the Khronos glTF validator on the files, all in one node
    process, and returns ``{str(path): report}`` with ``numErrors``, ``numWarnings``,
    ``numInfos``, ``numHints`` and ``messages`` (see ``tests/gltf_validate.mjs``).

    The validator is installed with npm on first use. Without node and npm the tests that need it
    are skipped, unless ``WILTFIT_REQUIRE_GLTF_VALIDATOR=1`` (CI sets it), which fails them.
    """
    import json
    import shutil
    import subprocess

    missing = [tool for tool in ("node", "npm") if shutil.which(tool) is None]
    if missing:
        reason = f"the Khronos glTF validator needs {' and '.join(missing)}, not found on PATH"
        if os.environ.get("WILTFIT_REQUIRE_GLTF_VALIDATOR") == "1":
            pytest.fail(reason + " (WILTFIT_REQUIRE_GLTF_VALIDATOR=1)")
        pytest.skip(reason)
    if not _gltf_validator_installed(GLTF_VALIDATOR_DIR):
        _install_gltf_validator(GLTF_VALIDATOR_DIR)

    def validate(*paths):
        names = [str(p) for p in paths]
        r = subprocess.run(["node", str(GLTF_VALIDATE_SCRIPT), str(GLTF_VALIDATOR_DIR), *names],
                           capture_output=True, text=True, timeout=300)
        if r.returncode != 0:
            pytest.fail(f"the glTF validator failed: {r.stderr.strip()[-500:]}")
        reports = json.loads(r.stdout)
        assert sorted(reports) == sorted(names)
        return reports

    return validate


def gltf_problems(reports: dict) -> list[str]:
    """The validator's errors and warnings (severity 0 and 1), one line each."""
    return [
        f"{name}: {m['code']} at {m['pointer'] or m['offset']}: {m['message']}"
        for name, report in reports.items()
        for m in report["messages"]
        if m["severity"] <= 1
    ] + [
        f"{name}: {report['numErrors']} errors, {report['numWarnings']} warnings"
        for name, report in reports.items()
        if report["numErrors"] or report["numWarnings"]
    ]


# ----------------------------------------------------------------------------- the command line
@pytest.fixture(scope="session")
def cache_dir():
    """The suite's persistent compilation cache, which every CLI subprocess shares."""
    JAX_CACHE.mkdir(parents=True, exist_ok=True)
    return JAX_CACHE


@pytest.fixture
def suite_cache(monkeypatch, cache_dir):
    """The CLI's compilation cache is the suite's, never the user's home; JAX's cache folder is
    left as it was."""
    monkeypatch.setenv("WILTFIT_CACHE_DIR", str(cache_dir))
    before = jax.config.jax_compilation_cache_dir
    yield
    jax.config.update("jax_compilation_cache_dir", before)


def cli_env(cache_dir) -> dict:
    """The environment of a ``wiltfit`` subprocess: the suite's cache, CPU, this checkout's
    sources first."""
    env = dict(os.environ, WILTFIT_CACHE_DIR=str(cache_dir), JAX_PLATFORMS="cpu", MPLBACKEND="Agg")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO / "src"), os.environ.get("PYTHONPATH", "")) if p)
    return env


def run_cli(argv) -> int:
    """``wiltfit ARGV`` in this process; argparse's own errors exit through SystemExit."""
    from wiltfit.cli import main

    try:
        return main(argv)
    except SystemExit as e:
        return int(e.code)
