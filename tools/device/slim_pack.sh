#!/usr/bin/env bash
# Re-pack the bundle that ../shared/device/pack.sh --with-pinocchio wrote (.device/part*) without
# what nothing runs on the GPU machine: the wheels are installed here (for CPython 3.12, the GPU
# machine's Python) into the bundle's site/, then C++ headers (boost alone: 150 MB), static
# libraries and CMake files are dropped and identical shared-library copies (lib.so, lib.so.N,
# lib.so.N.M: one file each in a wheel) become symlinks. 158 MB → 107 MB of xz, in PARTS parts
# (default 3; tools/device/README.md says when 2 fit). .device/stage.sh works unchanged (no wheels
# left to install; it adds site/cmeel.prefix/lib/python3*/site-packages to PYTHONPATH).
#
#   source .venv/bin/activate && bash ../shared/device/pack.sh --with-pinocchio && bash tools/device/slim_pack.sh [PARTS]
#
# Takes ~5 minutes here (xz -9e on 2 cores). Session 16 checked the result with a local CPython
# 3.12: pinocchio built the Panda with its 17 collision geometries, coal computed a distance,
# zenoh, clarabel and warp imported.
set -euo pipefail
parts=${1:-3}
dev=.device
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cat $(ls $dev/part*/chunk* | sort -V) | xz -dc | tar -C "$work" -x
if ! compgen -G "$work/wheels/*.whl" >/dev/null; then
  echo "slim_pack: no wheels in the bundle of .device/part* (already slim?): run ../shared/device/pack.sh --with-pinocchio first" >&2
  exit 2
fi
python3 -m pip install -q --no-index --no-deps --no-compile --target "$work/site" --upgrade \
  --python-version 3.12 --implementation cp --only-binary=:all: \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  "$work"/wheels/*.whl
rm -rf "$work/wheels"
prefix=$work/site/cmeel.prefix
rm -rf "$prefix/include" "$prefix/lib/cmake" "$prefix/lib64/cmake" "$prefix/share/doc"
find "$prefix" -name '*.a' -delete
(
  cd "$prefix/lib"
  for f in *.so *.so.*; do
    [[ -f $f && ! -L $f ]] || continue
    for g in "$f".*; do
      if [[ -f $g && ! -L $g ]] && cmp -s "$f" "$g"; then rm "$f" && ln -s "$g" "$f" && break; fi
    done
  done
)
tar -C "$work" -cf - site | xz -9e -T0 > "$work/bundle.tar.xz"
sha=$(sha256sum < "$work/bundle.tar.xz" | cut -d' ' -f1)
rm -rf $dev/part*
split -n "$parts" -d -a 1 "$work/bundle.tar.xz" "$work/c"
for ((i = 1; i <= parts; i++)); do
  mkdir -p $dev/part$i && mv "$work/c$((i - 1))" $dev/part$i/chunk$i
  printf 'parts=%s\nsha256=%s\n' "$parts" "$sha" > $dev/part$i/MANIFEST
done
ls -l $dev/part*/chunk*
