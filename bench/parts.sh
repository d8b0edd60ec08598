#!/usr/bin/env bash
# A directory through size limits (a device call brings back files of at most 16 MiB, 64 MiB in all, and
# carries at most 64 MiB): split it into numbered parts, join them back after checking every part.
#   bash bench/parts.sh split DIR PARTS_DIR MIB   # PARTS_DIR/NAME.tar.part00, part01, ... + NAME.sha256
#   bash bench/parts.sh join PARTS_DIR OUT_DIR    # checks the parts against NAME.sha256, unpacks NAME as OUT_DIR
set -euo pipefail
die() { echo "parts.sh: $*" >&2; exit 1; }
case "${1:-}" in
  split)
    [ $# -eq 4 ] || die "usage: split DIR PARTS_DIR MIB"
    src=${2%/}; parts=$3; mib=$4; name=$(basename "$src")
    [ -d "$src" ] || die "$src: no such directory"
    mkdir -p "$parts"
    rm -f "$parts/$name".tar.part* "$parts/$name.sha256"
    tar -cf - -C "$(dirname "$src")" "$name" | split -b "${mib}M" -d -a 2 - "$parts/$name.tar.part"
    (cd "$parts" && sha256sum "$name".tar.part* > "$name.sha256")
    echo "parts.sh: $src -> $(wc -l < "$parts/$name.sha256") part(s) of at most $mib MiB in $parts" ;;
  join)
    [ $# -eq 3 ] || die "usage: join PARTS_DIR OUT_DIR"
    parts=${2%/}; out=${3%/}
    sums=("$parts"/*.sha256)
    [ ${#sums[@]} -eq 1 ] && [ -f "${sums[0]}" ] || die "$parts: needs exactly one NAME.sha256"
    name=$(basename "${sums[0]}" .sha256)
    (cd "$parts" && sha256sum -c --quiet --strict "$name.sha256" > /dev/null 2>&1) \
      || die "$parts: a part of $name is missing or corrupt (sha256sum -c $name.sha256 says which)"
    mkdir -p "$(dirname "$out")"
    tmp=$(mktemp -d "$(dirname "$out")/.join-XXXXXX")
    (cd "$parts" && cat $(awk '{print $2}' "$name.sha256")) | tar -xf - -C "$tmp" || { rm -rf "$tmp"; die "$name: bad archive"; }
    rm -rf "$out" && mv "$tmp/$name" "$out" && rmdir "$tmp"
    echo "parts.sh: $parts -> $out" ;;
  *) die "usage: split DIR PARTS_DIR MIB | join PARTS_DIR OUT_DIR" ;;
esac
