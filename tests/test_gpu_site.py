"""benchmarks/gpu_site.py: which carried wheels a machine needs, on wheels the test writes itself (no pip, no net)."""

from __future__ import annotations

import importlib.util
import zipfile
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.tags import Tag

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("gpu_site", ROOT / "benchmarks" / "gpu_site.py")
assert spec is not None and spec.loader is not None
gpu_site = importlib.util.module_from_spec(spec)
spec.loader.exec_module(gpu_site)

PURE = "py3-none-any"


def wheel(folder: Path, name: str, version: str, *requires: str, tag: str = PURE) -> Path:
    """A wheel holding only its METADATA, with `requires` as its Requires-Dist lines."""
    path = folder / f"{name}-{version}-{tag}.whl"
    lines = [
        "Metadata-Version: 2.1",
        f"Name: {name}",
        f"Version: {version}",
        *(f"Requires-Dist: {r}" for r in requires),
    ]
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr(f"{name}-{version}.dist-info/METADATA", "\n".join(lines) + "\n")
    return path


def machine(**versions: str):
    """An `installed` lookup for a machine holding `versions` (names as pip spells them, '-' or '_')."""
    known = {name.replace("_", "-"): v for name, v in versions.items()}
    return lambda name: known.get(name.replace("_", "-"))


def needed(folder: Path, requirements: list[str], **installed: str) -> list[str]:
    chosen = gpu_site.wheels_needed(
        [Requirement(r) for r in requirements], gpu_site.wheels_in(folder), machine(**installed)
    )
    return sorted(path.name for path in chosen.values())


def test_only_what_the_machine_lacks_or_holds_too_old_is_installed(tmp_path):
    wheel(tmp_path, "transformers", "5.27.1", "huggingface-hub<3,>=2.4", "tokenizers<0.24,>=0.23.1", "numpy>=1.17")
    wheel(tmp_path, "huggingface_hub", "2.7.0", "httpx2<3,>=2", "tqdm>=4.42", 'tomli>=1.1; python_version < "3.0"')
    wheel(tmp_path, "httpx2", "2.18.1", "idna>=3.18", "anyio[trio]>=4.10")
    wheel(tmp_path, "idna", "3.22")
    wheel(tmp_path, "anyio", "4.16.0", "idna>=2.8")
    wheel(tmp_path, "tokenizers", "0.23.3")
    wheel(tmp_path, "tqdm", "4.70.2")
    # the image of the device: an older transformers and hub, tokenizers and numpy new enough, an old idna
    image = {"transformers": "5.17.0", "huggingface_hub": "1.33.0", "tokenizers": "0.23.2", "numpy": "2.5.2"}
    got = needed(tmp_path, ["transformers==5.27.1"], **image, tqdm="4.67.1", idna="3.10")
    assert got == [
        f"{n}-{PURE}.whl"
        for n in ("anyio-4.16.0", "httpx2-2.18.1", "huggingface_hub-2.7.0", "idna-3.22", "transformers-5.27.1")
    ]
    # a machine that already meets everything needs nothing; the marker that is false there (tomli) is not followed
    everything = {"transformers": "5.27.1", "huggingface-hub": "2.7.0", "httpx2": "2.18.1", "idna": "3.22"}
    assert (
        needed(
            tmp_path,
            ["transformers==5.27.1"],
            **everything,
            tokenizers="0.23.2",
            numpy="2.5.2",
            tqdm="4.70.2",
            anyio="4.16.0",
        )
        == []
    )


def test_a_requirement_nobody_meets_is_named(tmp_path):
    wheel(tmp_path, "transformers", "5.27.1", "kernels<0.20,>=0.19.1")
    with pytest.raises(gpu_site.MissingWheel, match=r"kernels<0.20,>=0.19.1 is needed \(this machine has none\)"):
        needed(tmp_path, ["transformers==5.27.1"])
    wheel(tmp_path, "kernels", "0.18.0")
    with pytest.raises(gpu_site.MissingWheel, match=r"the carried wheel is kernels 0\.18\.0"):
        needed(tmp_path, ["transformers==5.27.1"], kernels="0.17.0")


def test_a_carried_wheel_must_meet_what_the_installed_version_met_before_it(tmp_path):
    """One package asks for idna below 3.15 (the machine's 3.10 meets it), another for 3.18 or later: the carried
    3.22 would replace 3.10 for both, and meets only the second."""
    wheel(tmp_path, "top", "1.0", "old-user", "new-user")
    wheel(tmp_path, "old_user", "1.0", "idna<3.15")
    wheel(tmp_path, "new_user", "1.0", "idna>=3.18")
    wheel(tmp_path, "idna", "3.22")
    with pytest.raises(gpu_site.MissingWheel, match=r"idna<3.15 is needed, but the carried wheel is idna 3\.22"):
        needed(tmp_path, ["top"], idna="3.10")
    assert needed(tmp_path, ["new-user"], idna="3.10") == [f"idna-3.22-{PURE}.whl", f"new_user-1.0-{PURE}.whl"]


def test_wheels_for_another_python_or_twice_the_same_package_are_refused(tmp_path):
    wheel(tmp_path, "kernels", "0.19.1", tag="cp312-cp312-manylinux2014_x86_64")
    cp311 = frozenset({Tag("cp311", "cp311", "manylinux2014_x86_64"), Tag("py3", "none", "any")})
    with pytest.raises(gpu_site.MissingWheel, match=r"not built for this Python .*DEVICE_PYTHON"):
        gpu_site.wheels_in(tmp_path, cp311)
    cp312 = frozenset({Tag("cp312", "cp312", "manylinux2014_x86_64")})
    assert list(gpu_site.wheels_in(tmp_path, cp312)) == ["kernels"]
    wheel(tmp_path, "kernels", "0.19.2", tag="cp312-cp312-manylinux2014_x86_64")
    with pytest.raises(gpu_site.MissingWheel, match="two wheels of kernels"):
        gpu_site.wheels_in(tmp_path, cp312)
