#!/usr/bin/env bash
# Builds an arm64 (aarch64) Python 3.11 sysroot that runs deploy/infer_tflite.py under qemu user-mode
# emulation on an x86 machine, with LiteRT's own aarch64 wheel and its XNNPACK kernels:
#
#   tools/arm64_sysroot.sh                 # prints the sysroot's folder when it is ready
#   qemu-aarch64-static -cpu neoverse-n1 -L SYSROOT/cpus/neoverse-n1 SYSROOT/usr/bin/python3.11 \
#       deploy/infer_tflite.py MODEL IMAGE        (with PYTHONPATH=REPO:SYSROOT/site)
#
# Nothing arm64 is installed on the host: the Debian packages of python3.11 and its libraries are
# downloaded with a private apt configuration (arm64 lists of bookworm, an empty dpkg status, so apt
# resolves every dependency) and unpacked with dpkg-deb; the wheels are pip's aarch64 builds of the
# versions requirements.lock pins. Debian's qemu-user-static is installed if it is absent.
#
# qemu 7.2 passes the host's x86 /proc/cpuinfo through, and LiteRT's CPU detection then crashes. Each
# CPU model gets a root under SYSROOT/cpus/ whose proc/cpuinfo is an arm64 one for that model (the rest
# links to the sysroot): `-L SYSROOT/cpus/MODEL`. The models: cortex-a72 (NEON only), neoverse-n1
# (dotprod), max (i8mm, SVE2; run it as `-cpu max,sme=off`: with SME the depth is wrong).
#
# The sysroot is cached at $BANET_ARM64_SYSROOT (default ~/.cache/banet-tf/arm64-sysroot) and rebuilt
# only when this script or requirements.lock changes; it is built in a temporary folder and renamed
# into place, so an interrupted build leaves nothing half-made. About 150 MB of downloads.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
sysroot="${BANET_ARM64_SYSROOT:-${XDG_CACHE_HOME:-$HOME/.cache}/banet-tf/arm64-sysroot}"
python="${PYTHON:-python3}"
want="$(cat "${BASH_SOURCE[0]}" "$root/requirements.lock" | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$sysroot/.built-sha256" 2>/dev/null)" = "$want" ] && command -v qemu-aarch64-static >/dev/null; then
  echo "$sysroot"
  exit 0
fi
say() { echo "arm64-sysroot: $*" >&2; }

if ! command -v qemu-aarch64-static >/dev/null 2>&1; then
  say "installing qemu-user-static (Debian's package)"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq qemu-user-static >/dev/null
fi

mkdir -p "$(dirname "$sysroot")"
work="$(mktemp -d "$sysroot.tmp.XXXXXX")"
trap 'rm -rf "$work"' EXIT
build="$work/sysroot"
apt_dir="$work/apt"
mkdir -p "$build/site" "$apt_dir/lists/partial" "$apt_dir/cache/archives/partial"
touch "$apt_dir/status"
echo "deb [arch=arm64 signed-by=/usr/share/keyrings/debian-archive-keyring.gpg] http://deb.debian.org/debian bookworm main" \
  > "$apt_dir/sources.list"
cat > "$apt_dir/apt.conf" <<EOF
APT::Architecture "arm64";
APT::Architectures { "arm64"; };
APT::Sandbox::User "root";
Dir::State::Lists "$apt_dir/lists";
Dir::State::status "$apt_dir/status";
Dir::Cache "$apt_dir/cache";
Dir::Etc::SourceList "$apt_dir/sources.list";
Dir::Etc::SourceParts "/nonexistent";
EOF
say "downloading arm64 python3.11 and its libraries (Debian bookworm)"
APT_CONFIG="$apt_dir/apt.conf" apt-get update -qq
APT_CONFIG="$apt_dir/apt.conf" apt-get install -qq -y --download-only --no-install-recommends \
  python3.11 libstdc++6 libgcc-s1 >/dev/null
for deb in "$apt_dir"/cache/archives/*.deb; do dpkg-deb -x "$deb" "$build"; done

# The runtime's packages at the versions the project pins (requirements.lock), as aarch64 wheels.
packages=(ai-edge-litert numpy opencv-python-headless flatbuffers ml-dtypes protobuf tqdm typing-extensions
          backports-strenum)
pins=()
for name in "${packages[@]}"; do
  pin="$(grep -m1 -iE "^${name}==" "$root/requirements.lock" | cut -d' ' -f1)"
  [ -n "$pin" ] || { say "requirements.lock pins no $name"; exit 1; }
  pins+=("$pin")
done
say "downloading aarch64 wheels: ${pins[*]}"
if ! "$python" -m pip download -q --disable-pip-version-check --no-deps --only-binary=:all: --python-version 3.11 \
    --platform manylinux_2_28_aarch64 --platform manylinux_2_27_aarch64 --platform manylinux2014_aarch64 \
    -d "$work/wheels" "${pins[@]}" >"$work/pip.log" 2>&1; then
  tail -n 20 "$work/pip.log" >&2
  say "downloading the aarch64 wheels failed"
  exit 1
fi
for wheel in "$work"/wheels/*.whl; do "$python" -m zipfile -e "$wheel" "$build/site"; done

# One root per CPU model: the sysroot's folders linked, and an arm64 /proc/cpuinfo of that model.
cpuinfo() {  # part features
  printf 'processor\t: 0\nBogoMIPS\t: 50.00\nFeatures\t: %s\nCPU implementer\t: 0x41\n' "$2"
  printf 'CPU architecture: 8\nCPU variant\t: 0x0\nCPU part\t: %s\nCPU revision\t: 0\n\n' "$1"
}
base="fp asimd evtstrm aes pmull sha1 sha2 crc32 cpuid"
for model in cortex-a72 neoverse-n1 max; do
  cpu="$build/cpus/$model"
  mkdir -p "$cpu/proc"
  for entry in "$build"/*; do
    [ "$(basename "$entry")" = cpus ] || ln -s "../../$(basename "$entry")" "$cpu/$(basename "$entry")"
  done
  case "$model" in
    cortex-a72) cpuinfo 0xd08 "$base" ;;
    neoverse-n1) cpuinfo 0xd0c "$base atomics fphp asimdhp asimdrdm lrcpc dcpop asimddp ssbs" ;;
    max) cpuinfo 0xd49 "$base atomics fphp asimdhp asimdrdm lrcpc dcpop asimddp sve ssbs sve2 i8mm bf16" ;;
  esac > "$cpu/proc/cpuinfo"
done
echo "$want" > "$build/.built-sha256"

rm -rf "$sysroot"
mv "$build" "$sysroot"
say "ready: $sysroot ($(du -sh "$sysroot" | cut -f1))"
echo "$sysroot"
