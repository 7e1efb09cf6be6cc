"""Packages, their directories and their data: what pyproject.toml cannot state.

The operator page stays at the top level (``web/``, no ``__init__.py``) and travels in
the wheel as the package ``server.web`` (``package_dir`` maps it to ``web/``), every
file of it package data; each folder of ``web/`` (``web/js``) is listed as a package
too, as setuptools expects of data folders. ``[tool.setuptools.packages.find]``
cannot find a package without a directory of its own name, and ``package-data`` in
pyproject.toml would override the list here, so all three live in this file.
``server.paths.web_dir`` finds the page in a wheel (``server/web``) and in a checkout
or an editable install (``web/`` beside ``server/``). Everything else is in
pyproject.toml.
"""

from pathlib import Path

from setuptools import find_packages, setup

WEB = Path(__file__).resolve().parent / "web"
web_packages = [
    ".".join(("server", "web", *d.relative_to(WEB).parts)) for d in sorted(WEB.glob("**/"))
]

setup(
    packages=[*find_packages(include=["controller*", "hardware*", "server*"]), *web_packages],
    package_dir={"server.web": "web"},
    package_data={
        "controller": ["models/*.urdf", "models/*.toml"],
        "server": ["foxglove_schemas/*.json", "foxglove_schemas/LICENSE", "foxglove_schemas/*.md"],
        "hardware": ["models/*.toml"],
        **{package: ["*"] for package in web_packages},
    },
)
