"""Make docs/demo.jpg, the README's picture, from a demo run: ``python docs/make_readme_figure.py DEMO_DIR``."""

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.image import imread  # noqa: E402


def main(demo: Path) -> None:
    sets = sorted((demo / "reprocessed" / "session" / "sets").iterdir())
    panos = sets[0] / "panoramas"
    fig = plt.figure(figsize=(12, 7.4), dpi=90, facecolor="white")
    gs = fig.add_gridspec(2, 3, height_ratios=[1.35, 1], width_ratios=[1, 1, 1.3])
    for k, (path, title) in enumerate([(demo / "boards" / "a" / "00.png", "1. a board seen through camera a's mirror"),
                                       (demo / "images" / "a.png", "4. camera a's view of the room")]):
        ax = fig.add_subplot(gs[0, k])
        ax.imshow(imread(path), cmap="gray")
        ax.set_title(title, fontsize=10)
        ax.axis("off")
    ax = fig.add_subplot(gs[0, 2])
    ax.imshow(imread(demo / "reconstruction.png"))
    ax.set_title("5. the room reconstructed, against the truth", fontsize=10)
    ax.axis("off")
    ax = fig.add_subplot(gs[1, :])
    ax.imshow(imread(panos / "a.png"))
    ax.set_title("5. camera a's image unwarped to a panorama, derotated into the rig frame", fontsize=10)
    ax.axis("off")
    fig.tight_layout()
    fig.savefig(Path(__file__).with_name("demo.jpg"), pil_kwargs={"quality": 82})


if __name__ == "__main__":
    main(Path(sys.argv[1]))
