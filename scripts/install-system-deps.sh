#!/bin/sh
# Debian packages the GUI tests need: an X server (Xvfb) and the GL, EGL and XCB libraries that
# VTK and Qt load at run time (see the README and ../shared/HEADLESS.md). Without GL, VTK
# segfaults instead of raising, so these are not optional for the test suite.
set -e
SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends \
  xvfb xauth libegl1 libgl1-mesa-dri libgl1 libglx-mesa0 \
  libglib2.0-0 libdbus-1-3 libfontconfig1 libxkbcommon0 libxkbcommon-x11-0 \
  libxcb-cursor0 libxcb-icccm4 libxcb-image0 libxcb-keysyms1 \
  libxcb-render-util0 libxcb-render0 libxcb-shape0 libxcb-util1 libxcb-xkb1 \
  libxrender1 libxext6 libsm6 libice6 libxi6 libxrandr2 libxcursor1 libxinerama1 \
  libglu1-mesa libxft2 libxfixes3 libgomp1 >/dev/null
