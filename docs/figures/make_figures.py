"""Rebuild the README figure from the pretrained model: ``python docs/figures/make_figures.py``."""

import io
from pathlib import Path

from PIL import Image

from smlib.plotting import filmstrip
from smlib.runs import load_run
from smlib.sampling import generate

PAIRS = [("neutral", "walk"), ("depressed", "walk"), ("proud", "walk"), ("old", "walk"),
         ("angry", "kick"), ("childlike", "jump")]


def main() -> None:
    run = load_run()  # the pretrained model shipped with smlib
    images = []
    for style, content in PAIRS:
        clip = generate(run, styles=[style], contents=[content], n=1, seed=3)[0]
        buffer = io.BytesIO()
        filmstrip(clip, 6, title=f"{style} {content}", dpi=80).savefig(buffer, format="png", bbox_inches="tight")
        buffer.seek(0)
        images.append(Image.open(buffer).convert("RGB"))
    width, height = max(i.width for i in images), max(i.height for i in images)
    sheet = Image.new("RGB", (2 * width, 3 * height), "white")
    for k, image in enumerate(images):
        sheet.paste(image, ((k % 2) * width, (k // 2) * height))
    sheet.save(Path(__file__).with_name("generated_styles.png"), optimize=True)


if __name__ == "__main__":
    main()
