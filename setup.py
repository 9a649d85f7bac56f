"""Build steps pyproject.toml cannot declare: package data from the repository's top level, and
the optional compiled ray caster.

* ``schemas/*.schema.json`` and ``pipelines/*.toml`` live at the repository's top level (where
  people look for them) and are copied into ``instrack/_data/`` of every build, so a wheel or
  ``pip install .`` carries them (``instrack.resources`` finds either place).
* ``instrack/raster/_packets.cpp`` (the embree-packets kernel, a plain C ABI loaded with
  ctypes) is compiled against Debian's Embree 3 when its headers are there. When they are not,
  the build goes on without it, says so, and instrack uses the embreex backend.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent
DATA = {"schemas": "*.schema.json", "pipelines": "*.toml"}


class BuildPyWithData(build_py):
    """build_py that also copies the top-level schemas/ and pipelines/ into instrack/_data/."""

    def run(self):
        super().run()
        for sub, pattern in DATA.items():
            dst = Path(self.build_lib) / "instrack" / "_data" / sub
            dst.mkdir(parents=True, exist_ok=True)
            for f in sorted((HERE / sub).glob(pattern)):
                shutil.copy2(f, dst / f.name)


class OptionalBuildExt(build_ext):
    """Compile the packet kernel if possible; never fail the install over it."""

    def run(self):
        try:
            super().run()
        except Exception as exc:  # no compiler at all
            self._skip(exc)

    def build_extension(self, ext):
        try:
            super().build_extension(ext)
        except Exception as exc:  # CompileError / LinkError: no Embree 3 headers or library
            self._skip(exc)

    @staticmethod
    def _skip(exc):
        print("instrack: the embree-packets ray caster was NOT built "
              f"({type(exc).__name__}: {exc}).\n"
              "instrack: install Debian's libembree-dev and g++ "
              "(scripts/install-system-deps.sh) and reinstall for the fast path; "
              "until then --backend auto/embree uses embreex.", file=sys.stderr)


setup(
    cmdclass={"build_py": BuildPyWithData, "build_ext": OptionalBuildExt},
    ext_modules=[Extension("instrack.raster._packets", ["instrack/raster/_packets.cpp"],
                           libraries=["embree3"], language="c++",
                           extra_compile_args=["-O3"])],
)
