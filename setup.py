"""Package discovery for the root-as-package layout (metadata lives in pyproject.toml).

setuptools' own finder cannot prefix the found folders with ``ppor.``; this does, so every
package under the root ships in the wheel without a hand-kept list.
"""

from setuptools import find_packages, setup

setup(packages=["ppor", *(f"ppor.{p}" for p in find_packages(exclude=["tests", "tests.*"]))])
