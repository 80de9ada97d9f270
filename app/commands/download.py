"""`gassidy download`: fetch TUM RGB-D / BONN sequences into the data root.

    gassidy download tum/walk_xyz bonn/crowd
    gassidy download rgbd_dataset_freiburg1_rpy --data-root /data/slam
    gassidy download bonn/balloon --base-url http://mirror.example/rgbd     # mirror/<file>.zip
    gassidy download --list
"""
from __future__ import annotations

import argparse


def register(subparsers) -> argparse.ArgumentParser:
    from gassidy_core.data.download import BASE_URL_ENV

    p = subparsers.add_parser(
        "download",
        help="download TUM RGB-D / BONN sequences into the data root (resumable, checked)",
        description=(
            "Download each named sequence's official archive (TUM: .tgz, BONN: .zip) over HTTP(S) with a "
            "progress bar, resume a transfer that broke off, check its size and the unpacked folder (index "
            "files parse, every listed image is there and is a whole PNG), and unpack it into "
            "DATA_ROOT/<official folder> atomically: the folder is complete or absent. The archive is "
            "deleted afterwards. A sequence already there is left alone."),
    )
    p.add_argument("names", nargs="*", metavar="NAME",
                   help="short name (tum/walk_xyz, tum/fr1_rpy, bonn/crowd, ...) or official folder name "
                        "(rgbd_dataset_freiburg3_walking_xyz, rgbd_bonn_crowd)")
    p.add_argument("--data-root", metavar="DIR", default=None,
                   help="where the sequence folders go (default: $GASSIDY_DATA or ./data)")
    p.add_argument("--base-url", metavar="URL", default=None,
                   help=f"a mirror that keeps the official file names in one folder: URL/<folder>.tgz or "
                        f".zip (default: ${BASE_URL_ENV}, else the official hosts)")
    p.add_argument("--force", action="store_true", help="download again and replace a folder that is already there")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--list", action="store_true", help="print every known name and the archive it comes from")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from gassidy_core.data.download import all_archives, archive_for, download_sequence
    from gassidy_core.errors import DatasetError

    if args.list:
        for a in all_archives():
            print(f"{a.name:32s} {a.folder:50s} {a.url}")
        return 0
    if not args.names:
        raise DatasetError("name at least one sequence (e.g. gassidy download tum/walk_xyz); --list shows them")
    for name in args.names:             # every name checked before the first byte is fetched
        archive_for(name, args.base_url)
    for name in args.names:
        folder = download_sequence(name, args.data_root, base_url=args.base_url, force=args.force,
                                   progress=not args.quiet)
        print(f"{name}: {folder}", flush=True)
    return 0
