#!/usr/bin/env bash
# Fills ./.whl (git-ignored) with the wheels a GPU machine needs for the product's runs
# (`../shared/device/wheels.sh`), less what those runs never import, so that the tree and the
# wheels travel within the device's 64 MiB: mujoco's viewers (mujoco-studio, its wasm, PyOpenGL,
# glfw), rliable and what it needs (arch, pandas, pytz, tzdata; a test oracle here, not a
# dependency of the measures), and mujoco-mjx's test models (mujoco/mjx/test_data). Run from the
# project root; then carry [".whl"] and start the command with the install line
# (`bash ../shared/device/wheels.sh --install-line`).
set -euo pipefail
bash ../shared/device/wheels.sh >/dev/null
cd .whl
rm -f mujoco_studio-*.whl mujoco_studio_wasm-*.whl pyopengl-*.whl glfw-*.whl \
  rliable-*.whl arch-*.whl pandas-*.whl pytz-*.whl tzdata-*.whl
python3 - <<'PY'
import glob, os, zipfile
(src,) = glob.glob("mujoco_mjx-*.whl")
with zipfile.ZipFile(src) as zin, zipfile.ZipFile(src + ".tmp", "w", zipfile.ZIP_DEFLATED) as zout:
    for item in zin.infolist():
        if not item.filename.startswith("mujoco/mjx/test_data/"):
            zout.writestr(item, zin.read(item.filename))
os.replace(src + ".tmp", src)
PY
du -sh .
