"""How large a language a prepared dataset's captions use: sentences, words, verbs.

    python tools/caption_stats.py ~/.cache/dcmotion/datasets/bandai-namco [--split all]

Prints the number of captions, distinct sentences, distinct words and distinct verbs (the
lemmas of the captions' spaCy tokens, `word/POS` in texts/*.txt) and the mean words per
caption. For comparison, HumanML3D has 44,970 captions with a vocabulary of 5,371 words
(Guo et al., "Generating Diverse and Natural 3D Human Motions from Text", CVPR 2022).
"""

from __future__ import annotations

import argparse
import statistics
from collections import Counter

from dcmotion.data.folder import HumanML3DFolder


def caption_stats(folder: HumanML3DFolder, split: str) -> dict:
    """{captions, sentences, words, verbs, words_per_caption, top_verbs} over one split."""
    sentences, words, verbs, lengths = set(), Counter(), Counter(), []
    for name in folder.read_split(split):
        for cap in folder.read_captions(name):
            sentences.add(cap.caption)
            lengths.append(len(cap.caption.split()))
            for word, pos in cap.pairs:
                words[word] += 1
                if pos == "VERB":
                    verbs[word] += 1
    return {
        "captions": len(lengths),
        "sentences": len(sentences),
        "words": len(words),
        "verbs": len(verbs),
        "words_per_caption": statistics.mean(lengths) if lengths else 0.0,
        "top_verbs": verbs.most_common(10),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", help="a HumanML3D-format dataset folder")
    parser.add_argument("--split", default="all", help="split file to count (default all)")
    args = parser.parse_args()
    stats = caption_stats(HumanML3DFolder(args.data), args.split)
    print(
        f"{args.data} ({args.split}): {stats['captions']} captions, {stats['sentences']} "
        f"distinct sentences, {stats['words']} distinct words, {stats['verbs']} distinct "
        f"verbs, {stats['words_per_caption']:.1f} words per caption"
    )
    print("most frequent verbs:", ", ".join(f"{v} {n}" for v, n in stats["top_verbs"]))


if __name__ == "__main__":
    main()
