"""Installs into a folder of its own the carried wheels (benchmarks/gpu_wheels.sh) that a machine's Python needs for
some requirements: each requirement, and each of its wheel's own, that the packages already there do not satisfy.
The device image's packages stay where they do (its numpy, built against its torch, among them); the folder goes
first on PYTHONPATH.

    python3 benchmarks/gpu_site.py WHEELS TARGET REQUIREMENT...   # e.g. .gpu-wheels /tmp/site transformers==5.27.1

Why not pip's resolver: `pip install --target` installs every dependency again whatever is there, and a venv made
from the image's interpreter (itself a venv) does not see the image's torch.
"""

from __future__ import annotations

import subprocess
import sys
import zipfile
from collections.abc import Callable
from email.parser import Parser
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from packaging.requirements import Requirement
from packaging.tags import Tag, sys_tags
from packaging.utils import NormalizedName, canonicalize_name, parse_wheel_filename
from packaging.version import Version


class MissingWheel(RuntimeError):
    """A requirement that neither the machine's packages nor the carried wheels satisfy."""


def wheels_in(
    folder: Path, supported: frozenset[Tag] = frozenset(sys_tags())
) -> dict[NormalizedName, tuple[Version, Path]]:
    """The carried wheels by package name (one version each, as gpu_wheels.sh downloads them), each checked to be
    built for this interpreter (`supported`: its tags)."""
    found: dict[NormalizedName, tuple[Version, Path]] = {}
    for wheel in sorted(folder.glob("*.whl")):
        name, wheel_version, _, tags = parse_wheel_filename(wheel.name)
        if name in found:
            raise MissingWheel(f"{folder}: two wheels of {name} ({found[name][1].name}, {wheel.name}); keep one")
        if not tags & supported:
            raise MissingWheel(
                f"{wheel.name} is not built for this Python ({sys.version_info.major}.{sys.version_info.minor}): "
                "download for it (DEVICE_PYTHON=X.Y bash benchmarks/gpu_wheels.sh)"
            )
        found[name] = (wheel_version, wheel)
    return found


def requirements_of(wheel: Path) -> list[Requirement]:
    """The Requires-Dist lines of a wheel's METADATA."""
    with zipfile.ZipFile(wheel) as archive:
        metadata = next(n for n in archive.namelist() if n.endswith(".dist-info/METADATA") and n.count("/") == 1)
        message = Parser().parsestr(archive.read(metadata).decode())
    return [Requirement(line) for line in message.get_all("Requires-Dist") or []]


def installed_version(name: str) -> str | None:
    try:
        return version(name)
    except PackageNotFoundError:
        return None


def wheels_needed(
    requirements: list[Requirement],
    carried: dict[NormalizedName, tuple[Version, Path]],
    installed: Callable[[str], str | None] = installed_version,
) -> dict[NormalizedName, Path]:
    """The carried wheels to install so that `requirements` hold, transitively: a requirement already met by an
    installed version is left to it, unless a later one needs the carried wheel, which must then meet both
    (extras are not followed; environment markers are evaluated here)."""
    chosen: dict[NormalizedName, Path] = {}
    seen: dict[NormalizedName, list[Requirement]] = {}  # every requirement on each name so far
    queue = list(requirements)
    while queue:
        requirement = queue.pop(0)
        if requirement.marker is not None and not requirement.marker.evaluate({"extra": ""}):
            continue
        name = canonicalize_name(requirement.name)
        seen.setdefault(name, []).append(requirement)
        if name in chosen:
            _check_carried(requirement, name, carried[name][0])
            continue
        present = installed(requirement.name)
        if present is not None and requirement.specifier.contains(present, prereleases=True):
            continue
        if name not in carried:
            have = f"this machine has {present}" if present else "this machine has none"
            raise MissingWheel(f"{requirement} is needed ({have}) and no wheel of it was carried")
        wheel_version, wheel = carried[name]
        for earlier in seen[name]:  # the ones the installed version met, too: the carried wheel replaces it
            _check_carried(earlier, name, wheel_version)
        chosen[name] = wheel
        queue.extend(requirements_of(wheel))
    return chosen


def _check_carried(requirement: Requirement, name: NormalizedName, carried_version: Version) -> None:
    if not requirement.specifier.contains(carried_version, prereleases=True):
        raise MissingWheel(f"{requirement} is needed, but the carried wheel is {name} {carried_version}")


def main() -> None:
    if len(sys.argv) < 4:
        raise SystemExit(__doc__)
    folder, target = Path(sys.argv[1]), Path(sys.argv[2])
    try:
        chosen = wheels_needed([Requirement(r) for r in sys.argv[3:]], wheels_in(folder))
    except MissingWheel as error:
        raise SystemExit(f"gpu_site: {error}") from error
    for name, wheel in chosen.items():
        print(f"gpu_site: {name}: this machine's {installed_version(name) or 'none'} -> {wheel.name}")
    if chosen:
        pip = [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-index", "--target", str(target)]
        status = subprocess.run([*pip, *map(str, chosen.values())]).returncode
        if status:
            raise SystemExit(f"gpu_site: pip could not install the wheels into {target} (status {status}; above)")


if __name__ == "__main__":
    main()
