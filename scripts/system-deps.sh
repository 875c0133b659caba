#!/usr/bin/env bash
# Install the system packages the runtime and the shader build need, only when missing.
#
# Mesa's lavapipe gained acceleration structures after bookworm's own 22.3, so
# mesa-vulkan-drivers comes from bookworm-backports (25.x). The backports suite is enabled by
# reusing the URI already configured for the machine's Debian suite: no mirror host is named here.
set -euo pipefail

SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi

need=()
for pkg in libvulkan1 glslang-tools vulkan-validationlayers; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need+=("$pkg")
done
mesa_version=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)
need_mesa=1
if [ -n "$mesa_version" ] && dpkg --compare-versions "$mesa_version" ge 25; then need_mesa=0; fi

if [ ${#need[@]} -eq 0 ] && [ $need_mesa -eq 0 ]; then
  echo "system-deps: all present (mesa-vulkan-drivers $mesa_version)"
  exit 0
fi

codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-bookworm}")
backports="${codename}-backports"
if [ $need_mesa -eq 1 ] && ! grep -rqs -- "$backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
  # The URI of the suite named after the codename, from deb822 or one-line sources.
  uri=$(awk -v c="$codename" '
      /^URIs:/ {u=$2} /^Suites:/ {for (i=2;i<=NF;i++) if ($i==c && u!="") {print u; exit}}
    ' /etc/apt/sources.list.d/*.sources 2>/dev/null || true)
  if [ -z "$uri" ]; then
    uri=$(awk -v c="$codename" '$1=="deb" {for (i=2;i<=NF;i++) if ($i ~ /^[a-z]+:\/\//) {u=$i; if ($(i+1)==c) {print u; exit}}}' \
      /etc/apt/sources.list 2>/dev/null || true)
  fi
  if [ -z "$uri" ]; then
    echo "system-deps: cannot find the apt URI for '$codename' to enable $backports" >&2
    exit 1
  fi
  echo "system-deps: enabling $backports from $uri"
  printf 'Types: deb\nURIs: %s\nSuites: %s\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
    "$uri" "$backports" | $SUDO tee /etc/apt/sources.list.d/himalaya-backports.sources >/dev/null
fi

export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
if [ $need_mesa -eq 1 ]; then
  $SUDO apt-get install -y -qq -t "$backports" mesa-vulkan-drivers
fi
if [ ${#need[@]} -gt 0 ]; then
  $SUDO apt-get install -y -qq "${need[@]}"
fi
echo "system-deps: mesa-vulkan-drivers $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers)"
