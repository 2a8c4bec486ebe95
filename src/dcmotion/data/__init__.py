"""Data: the HumanML3D / KIT-ML folder format (read and write), captions, Datasets and collate.

captions.py  `caption#word/POS ...#start#end` lines <-> `Caption`
folder.py    `HumanML3DFolder` (reader) and `write_clip` / `write_split` / `write_statistics`
dataset.py   `Text2MotionDataset` (the T2M protocol), `MotionWindowDataset`, `collate`
"""

from dcmotion.data.captions import (
    Caption,
    CaptionFormatError,
    format_caption_line,
    format_captions,
    parse_caption_line,
    parse_captions,
    read_captions,
    write_captions,
)
from dcmotion.data.dataset import (
    Entry,
    MotionItem,
    MotionWindowDataset,
    Text2MotionDataset,
    TrainingBatch,
    build_entries,
    collate,
)
from dcmotion.data.folder import (
    BadClip,
    Clip,
    DataFolderError,
    HumanML3DFolder,
    LoadedSplit,
    SplitNotFoundError,
    skeleton_for_dim,
    write_clip,
    write_split,
    write_statistics,
)

__all__ = [
    "BadClip",
    "Caption",
    "CaptionFormatError",
    "Clip",
    "DataFolderError",
    "Entry",
    "HumanML3DFolder",
    "LoadedSplit",
    "TrainingBatch",
    "MotionItem",
    "MotionWindowDataset",
    "SplitNotFoundError",
    "Text2MotionDataset",
    "build_entries",
    "collate",
    "format_caption_line",
    "format_captions",
    "parse_caption_line",
    "parse_captions",
    "read_captions",
    "skeleton_for_dim",
    "write_captions",
    "write_clip",
    "write_split",
    "write_statistics",
]
