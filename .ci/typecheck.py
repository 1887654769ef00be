"""Type check slrigid and slrigid.factors with mypy (settings: pyproject.toml's [tool.mypy]).

factors/ ships as slrigid.factors (pyproject's package-dir), which mypy cannot see in a
checkout: its module names follow the folders, so factors/ would be a top-level ``factors``,
and it does not follow an editable install's import hook. So the package is laid out as
installed, in build/typecheck/slrigid/: a symbolic link to each entry of slrigid/, and one for
each mapped subpackage (slrigid/factors -> factors/), read from pyproject's package-dir so that
the two cannot drift apart. mypy runs there (``-p slrigid``, its cache kept between runs) and
the paths in its messages are mapped back to the checkout's (slrigid/factors/x.py ->
factors/x.py).

Usage: python .ci/typecheck.py [mypy options]; exit status: mypy's (non-zero on any error).
"""

import os
import shutil
import subprocess
import sys
import tomllib

repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
stage = os.path.join(repo, "build", "typecheck")
with open(os.path.join(repo, "pyproject.toml"), "rb") as fh:
    package_dir = tomllib.load(fh)["tool"]["setuptools"]["package-dir"]

top = os.path.join(stage, "slrigid")
shutil.rmtree(top, ignore_errors=True)
os.makedirs(top)
src = os.path.join(repo, package_dir["slrigid"])
for name in sorted(os.listdir(src)):
    if name != "__pycache__":
        os.symlink(os.path.join(src, name), os.path.join(top, name))
back = {}  # staged path prefix -> checkout path prefix, longest first
for package, folder in package_dir.items():
    staged = package.replace(".", "/") + "/"
    back[staged] = folder.rstrip("/") + "/"
    if package != "slrigid":
        os.symlink(os.path.join(repo, folder), os.path.join(stage, *package.split(".")))
order = sorted(back, key=len, reverse=True)

run = subprocess.run(
    [sys.executable, "-m", "mypy", "--config-file", os.path.join(repo, "pyproject.toml"),
     "-p", "slrigid", *sys.argv[1:]],
    cwd=stage, stdout=subprocess.PIPE, text=True, check=False,
)
for line in run.stdout.splitlines():
    prefix = next((p for p in order if line.startswith(p)), None)
    print(back[prefix] + line[len(prefix):] if prefix else line)
sys.exit(run.returncode)
