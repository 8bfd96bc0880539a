"""Package discovery for the root-as-package layout (metadata lives in pyproject.toml).

setuptools' own finder cannot prefix the found folders with ``ppor.``; this does, so every
package under the root ships in the wheel without a hand-kept list. This file itself sits
in the root package's folder, so the wheel build leaves it out.
"""

from setuptools import find_packages, setup
from setuptools.command.build_py import build_py


class BuildPy(build_py):
    def find_package_modules(self, package, package_dir):  # noqa: ANN001, ANN201
        found = super().find_package_modules(package, package_dir)
        return [m for m in found if (m[0], m[1]) != ("ppor", "setup")]


setup(
    packages=["ppor", *(f"ppor.{p}" for p in find_packages(exclude=["tests", "tests.*"]))],
    cmdclass={"build_py": BuildPy},
)
