"""A photo corpus for pretraining from Debian's wallpaper packages (no target-domain content).

The homography stages (SH100/SH200) and the 3D procedural stage of pretraining need natural
photos, many more than scikit-image's dozen. Debian ships free photo collections as wallpaper
packages; most of their files are abstract art (flat gradients, vector shapes) with too few
keypoints to teach matching, so :data:`DEBIAN_PHOTOS` lists the files that are photographs, picked
by eye from contact sheets of every raster image in ``gnome-backgrounds``, ``mate-backgrounds``,
``plasma-workspace-wallpapers``, ``ukui-wallpapers``, ``lomiri-wallpapers*`` and
``sway-backgrounds`` (one resolution per Plasma wallpaper; its ``screenshot`` previews are
skipped). Install the packages with ``make pretrain-data``
(:data:`DEBIAN_PHOTO_PACKAGES`); licences: :data:`PACKAGE_LICENCES` and each package's
``/usr/share/doc/PKG/copyright``.
"""

from __future__ import annotations

from pathlib import Path

#: Where Debian installs the photos; corpus names are relative to it.
DEBIAN_ROOT = Path("/usr/share")

#: (Debian package, absolute path of a photograph it installs).
DEBIAN_PHOTOS: tuple[tuple[str, str], ...] = (
    ("lomiri-wallpapers-16.04", "/usr/share/backgrounds/Bridge_by_Sander_Klootwijk.jpg"),
    ("lomiri-wallpapers-16.04", "/usr/share/backgrounds/Dragonfly_by_Bolly.jpg"),
    ("lomiri-wallpapers-20.04", "/usr/share/backgrounds/Kleiber_by_Lukas_Baubkus.jpg"),
    ("lomiri-wallpapers-16.04", "/usr/share/backgrounds/Picture_0B_by_freespace.jpg"),
    ("lomiri-wallpapers-16.04", "/usr/share/backgrounds/Picture_1A_by_freespace.jpg"),
    ("lomiri-wallpapers-16.04", "/usr/share/backgrounds/Wine_by_Jakkub_Mede.jpg"),
    ("lomiri-wallpapers-16.04", "/usr/share/backgrounds/aitzgorri_by_Aitzol_Berasategi.jpg"),
    ("lomiri-wallpapers-16.04", "/usr/share/backgrounds/free_by_Peter_Nerlich.jpg"),
    ("lomiri-wallpapers-16.04", "/usr/share/backgrounds/friends_by_Aitzol_Berasategi.jpg"),
    ("lomiri-wallpapers-16.04", "/usr/share/backgrounds/life_by_Aitzol_Berasategi.jpg"),
    ("mate-backgrounds", "/usr/share/backgrounds/mate/nature/Aqua.jpg"),
    ("mate-backgrounds", "/usr/share/backgrounds/mate/nature/Blinds.jpg"),
    ("mate-backgrounds", "/usr/share/backgrounds/mate/nature/Dune.jpg"),
    ("mate-backgrounds", "/usr/share/backgrounds/mate/nature/FreshFlower.jpg"),
    ("mate-backgrounds", "/usr/share/backgrounds/mate/nature/Garden.jpg"),
    ("mate-backgrounds", "/usr/share/backgrounds/mate/nature/GreenMeadow.jpg"),
    ("mate-backgrounds", "/usr/share/backgrounds/mate/nature/LadyBird.jpg"),
    ("mate-backgrounds", "/usr/share/backgrounds/mate/nature/RainDrops.jpg"),
    ("mate-backgrounds", "/usr/share/backgrounds/mate/nature/Storm.jpg"),
    ("mate-backgrounds", "/usr/share/backgrounds/mate/nature/TwoWings.jpg"),
    ("mate-backgrounds", "/usr/share/backgrounds/mate/nature/Wood.jpg"),
    ("mate-backgrounds", "/usr/share/backgrounds/mate/nature/YellowFlower.jpg"),
    ("lomiri-wallpapers-16.04", "/usr/share/backgrounds/picosdeeuropa_by_Aitzol_Berasategi.jpg"),
    ("lomiri-wallpapers-16.04", "/usr/share/backgrounds/seeding_by_Clements_Engelhardt.jpg"),
    ("lomiri-wallpapers-16.04", "/usr/share/backgrounds/sunset_by_Aitzol_Berasategi.jpg"),
    (
        "plasma-workspace-wallpapers",
        "/usr/share/wallpapers/BytheWater/contents/images/2560x1600.jpg",
    ),
    (
        "plasma-workspace-wallpapers",
        "/usr/share/wallpapers/ColdRipple/contents/images/2560x1600.jpg",
    ),
    (
        "plasma-workspace-wallpapers",
        "/usr/share/wallpapers/EveningGlow/contents/images/2560x1600.jpg",
    ),
    (
        "plasma-workspace-wallpapers",
        "/usr/share/wallpapers/FallenLeaf/contents/images/2560x1600.jpg",
    ),
    ("plasma-workspace-wallpapers", "/usr/share/wallpapers/Grey/contents/images/2560x1600.jpg"),
    (
        "plasma-workspace-wallpapers",
        "/usr/share/wallpapers/OneStandsOut/contents/images/2560x1600.jpg",
    ),
    ("plasma-workspace-wallpapers", "/usr/share/wallpapers/Path/contents/images/2560x1600.jpg"),
    (
        "plasma-workspace-wallpapers",
        "/usr/share/wallpapers/summer_1am/contents/images/2560x1600.jpg",
    ),
)

DEBIAN_PHOTO_PACKAGES: tuple[str, ...] = tuple(sorted({p for p, _ in DEBIAN_PHOTOS}))

PACKAGE_LICENCES: dict[str, str] = {
    "lomiri-wallpapers-16.04": "CC-BY-4.0, CC-BY-SA-3.0/4.0 or CC0 per file",
    "lomiri-wallpapers-20.04": "CC-BY-4.0, CC-BY-SA-3.0/4.0 or CC0 per file",
    "mate-backgrounds": "GPL-2+",
    "plasma-workspace-wallpapers": "LGPL-3 (metadata.json of each wallpaper)",
}


class PhotoCorpusError(FileNotFoundError):
    """The Debian photo packages are not installed."""


def debian_photos(strict: bool = True) -> list[Path]:
    """The installed photographs of :data:`DEBIAN_PHOTOS`, in list order.

    Args:
        strict: raise :class:`PhotoCorpusError` when any listed photo is missing (a corpus
            that silently shrinks would change every pretraining result); else skip them.
    """
    found = [Path(f) for _, f in DEBIAN_PHOTOS if Path(f).is_file()]
    if strict and len(found) < len(DEBIAN_PHOTOS):
        missing = sorted({p for p, f in DEBIAN_PHOTOS if not Path(f).is_file()})
        raise PhotoCorpusError(
            f"{len(DEBIAN_PHOTOS) - len(found)} of {len(DEBIAN_PHOTOS)} photos of the Debian "
            f"corpus are missing (packages: {', '.join(missing)}). Install them with "
            "`make pretrain-data` (apt-get install " + " ".join(DEBIAN_PHOTO_PACKAGES) + ")"
        )
    return found
