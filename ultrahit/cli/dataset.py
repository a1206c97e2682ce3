"""What the ``ultrahit dataset`` sub-commands do: ``info`` (summary, consistency check, PNG),
``import-ultrabot`` and ``export-ultrabot``. Their arguments are built in :mod:`.pipeline`,
which imports this module only when the command runs (``ultrahit.data`` takes a second to load)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def default_summary_png(path: Path) -> Path:
    """PATH_summary.png beside the dataset folder (a free numbered name if that exists)."""
    from ..data.info import free_png_path
    root = path.resolve()  # "." has no name; its resolved folder does
    return free_png_path(root.with_name(root.name + "_summary.png"))


def run_dataset(args: argparse.Namespace) -> int:
    """`ultrahit dataset ACTION`; bad input is a ValueError (one line from the CLI)."""
    if args.action == "import-ultrabot":
        from ..data import DatasetLockedError, IncompleteEpisodeError, import_ultrabot_csv
        size = None if args.keep_size else tuple(args.image_size)
        if size is not None and min(size) < 1:
            raise ValueError(f"--image-size must be positive, got {size}")
        try:
            saved = import_ultrabot_csv(args.csv, args.dest, split=args.split, image_size=size, fps=args.fps,
                                        image_root=Path(args.image_root) if args.image_root else None)
        except (DatasetLockedError, IncompleteEpisodeError, FileExistsError) as e:
            raise ValueError(str(e)) from None
        print(f"{args.dest}: imported {len(saved)} episodes ({saved[0]}..{saved[-1]}) from {args.csv}"
              if saved else f"{args.csv} has no rows; nothing imported")
        return 0
    if args.action == "export-ultrabot":
        from ..data import export_ultrabot_csv
        from ..data.layout import read_info
        read_info(Path(args.path))  # a clear error for a folder that is not a dataset
        try:
            out = export_ultrabot_csv(args.path, args.out, splits=tuple(args.split) if args.split else None)
        except (FileExistsError, KeyError) as e:
            raise ValueError(str(e).strip("'\"")) from None
        print(f"exported to {out}")
        return 0
    from ..data.info import check_dataset, dataset_summary, format_summary, summary_png
    from ..data.layout import DatasetFormatError
    path = Path(args.path)
    if not path.is_dir():
        raise ValueError(f"{args.path} is not a folder (a dataset is a folder with meta/info.json)")
    if args.png is not None and Path(args.png).is_dir():
        raise ValueError(f"--png {args.png} is a folder; give the PNG file to write, "
                         f"e.g. {Path(args.png) / 'summary.png'}")
    if args.png is not None and Path(args.png).exists():
        raise ValueError(f"{args.png} exists; a summary never overwrites a file: pass another --png or remove it")
    problems, notes = check_dataset(path)
    try:
        s = dataset_summary(path)
    except DatasetFormatError as e:
        if not problems:
            raise
        for p in problems:
            print(f"ultrahit dataset info: inconsistent: {p}", file=sys.stderr)
        print(f"ultrahit dataset info: no summary: {e}", file=sys.stderr)
        return 1
    print(format_summary(s))
    for n in notes:
        print(f"note: {n}")
    png = summary_png(s, Path(args.png) if args.png is not None else default_summary_png(path))
    print(f"png: {png}")
    for p in problems:
        print(f"ultrahit dataset info: inconsistent: {p}", file=sys.stderr)
    return 1 if problems else 0
