"""Choose a Mitsuba variant without ever letting an LLVM abort reach the user.

Mitsuba's JIT (``llvm_*`` variants) loads a shared libLLVM at the first JIT use. On this
project's machines: drjit 1.4.0 (mitsuba 3.9.0) works with LLVM 15 and refuses 14;
drjit 1.5.0 (mitsuba 3.9.1) *aborts the process* with LLVM 15 and 16 and works with 19. An abort
cannot be caught, so the version is checked here, before Mitsuba is asked for an LLVM variant, and
``scalar_rgb`` (about 3x slower) is used with a warning when no usable LLVM is found.
"""

from __future__ import annotations

import glob
import logging
import os
import re
from functools import lru_cache

logger = logging.getLogger(__name__)

#: Environment variable drjit reads to find libLLVM (honoured here too).
LLVM_PATH_ENV = "DRJIT_LIBLLVM_PATH"
#: Force a variant (e.g. "scalar_rgb") regardless of the detection.
VARIANT_ENV = "USDRELIGHT_MITSUBA_VARIANT"
_SEARCH_GLOBS = ("/usr/lib/x86_64-linux-gnu/libLLVM*.so*", "/usr/lib/aarch64-linux-gnu/libLLVM*.so*",
                 "/usr/lib/llvm-*/lib/libLLVM*.so*", "/usr/local/lib/libLLVM*.so*", "/opt/homebrew/opt/llvm/lib/libLLVM*.dylib")


def _llvm_major(path: str) -> int | None:
    match = re.search(r"libLLVM[-.]?(\d+)", os.path.basename(path)) or re.search(r"llvm-(\d+)", path)
    return int(match.group(1)) if match else None


def installed_llvm_versions() -> dict[int, str]:
    """{major version: library path} of the shared libLLVMs found on this machine."""
    found: dict[int, str] = {}
    override = os.environ.get(LLVM_PATH_ENV)
    paths = [override] if override else [p for pattern in _SEARCH_GLOBS for p in sorted(glob.glob(pattern))]
    for path in paths:
        major = _llvm_major(path)
        if major is not None and os.path.exists(path):
            found.setdefault(major, path)
    return found


def _drjit_version() -> tuple[int, int]:
    from importlib.metadata import version

    major, minor, *_ = (int(x) for x in re.findall(r"\d+", version("drjit"))[:2] + ["0"])
    return major, minor


def usable_llvm(drjit_version: tuple[int, int], llvm_versions: list[int]) -> int | None:
    """The LLVM major version drjit would load safely, or None.

    drjit < 1.5 needs LLVM >= 15; drjit 1.5 aborts with 15/16 and is known to work with 19.
    """
    if not llvm_versions:
        return None
    best = max(llvm_versions)  # drjit prefers the newest it finds
    minimum = 15 if drjit_version < (1, 5) else 17
    return best if best >= minimum else None


@lru_cache(maxsize=1)
def select_variant(preferred: str = "llvm_ad_rgb") -> str:
    """Set and return the Mitsuba variant to use (``preferred`` when its LLVM is safe)."""
    import mitsuba as mi

    forced = os.environ.get(VARIANT_ENV)
    if forced:
        mi.set_variant(forced)
        return forced
    if preferred.startswith("llvm"):
        versions = installed_llvm_versions()
        llvm = usable_llvm(_drjit_version(), list(versions))
        if llvm is None:
            logger.warning(
                "no libLLVM usable by drjit %s was found (found: %s); rendering with scalar_rgb (about 3x slower). "
                "Install Debian's libllvm15 (mitsuba 3.9.0) or libllvm19, or set %s",
                ".".join(map(str, _drjit_version())), sorted(versions) or "none", LLVM_PATH_ENV)
            preferred = "scalar_rgb"
    mi.set_variant(preferred)
    return preferred
