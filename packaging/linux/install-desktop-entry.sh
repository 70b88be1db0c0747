#!/bin/sh
# Adds Lumistage to the desktop menu of the current user (or of everyone with --system, as root):
# the desktop entry with this folder's absolute path, the icon, and a `lumistage` link in
# ~/.local/bin (or /usr/local/bin). Run it again after moving or upgrading the folder.
set -eu
HERE=$(cd "$(dirname "$0")" && pwd)
EXE="$HERE/lumistage"
[ -x "$EXE" ] || { echo "install-desktop-entry.sh: $EXE not found" >&2; exit 1; }
if [ "${1:-}" = "--system" ]; then
  APPS=/usr/share/applications; ICONS=/usr/share/icons/hicolor/scalable/apps; BIN=/usr/local/bin
else
  DATA=${XDG_DATA_HOME:-$HOME/.local/share}
  APPS=$DATA/applications; ICONS=$DATA/icons/hicolor/scalable/apps; BIN=$HOME/.local/bin
fi
mkdir -p "$APPS" "$ICONS" "$BIN"
sed -e "s|^Exec=lumistage |Exec=\"$EXE\" |" -e "s|^TryExec=lumistage\$|TryExec=$EXE|" \
  "$HERE/lumistage.desktop" > "$APPS/lumistage.desktop.tmp"
mv "$APPS/lumistage.desktop.tmp" "$APPS/lumistage.desktop"
cp "$HERE/lumistage.svg" "$ICONS/lumistage.svg"
ln -sf "$EXE" "$BIN/lumistage"
command -v update-desktop-database >/dev/null 2>&1 && update-desktop-database "$APPS" || true
echo "installed $APPS/lumistage.desktop, $ICONS/lumistage.svg and $BIN/lumistage -> $EXE"
