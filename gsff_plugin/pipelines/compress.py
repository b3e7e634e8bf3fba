"""A map folder re-stored in another descriptor codec without rebuilding (``gsff compress``).

``compress_folder`` reads the map with its tracks, trains the codec on its descriptors
(``adapters.quantizer.compress_map``, as a build with ``export.descriptors`` would), and writes a complete map
folder atomically: ``descriptors.h5`` in the new codec and a new ``build.json``; ``sparse/`` and ``features.h5``
are copied unchanged, or, with ``track_views``, re-written with each point's strongest views
(``adapters.hloc_export``). With ``ivf_lists`` > 0 it also trains the matcher's inverted-file index on the
descriptors as stored (``adapters.inverted_index.train_coarse``) and stores it in ``descriptors.h5``.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

from ..adapters.atomic import atomic_folder
from ..adapters.descriptors_file import write_descriptors
from ..adapters.hloc_export import read_export, write_export
from ..adapters.inverted_index import train_coarse
from ..adapters.map_io import (
    BUILD_FILE,
    DESCRIPTORS_FILE,
    FEATURES_FILE,
    FORMAT_VERSION,
    SPARSE_DIR,
    build_record,
    read_map,
)
from ..adapters.outputs import check_output
from ..adapters.quantizer import compress_map
from ..errors import InvalidConfigError
from ..gsff_map import GSFFMap


def compress_folder(map_dir: str | Path, out_dir: str | Path, codec: str, seed: int | None = None,
                    overwrite: bool = False, ivf_lists: int = 0, track_views: int = 0) -> GSFFMap:
    """Write the map folder ``map_dir`` to ``out_dir`` with its descriptors in ``codec`` (``codec.CODECS``);
    returns the map as stored there. ``seed``: the codec's k-means seed (None: the map's ``select.seed``, as its
    build would have used). ``out_dir`` may not exist unless ``overwrite`` (then only a map folder is replaced) and
    is never ``map_dir`` or inside it. ``ivf_lists``: lists of the stored inverted-file index (0: none).
    ``track_views`` > 0: the hloc export keeps each point's ``track_views`` views of largest weight
    (``Observations.strongest``), the files a build with ``export.track_views`` = ``track_views`` writes; a map
    whose export already keeps fewer (``export.track_views`` below it) is refused. 0: the export as it is."""
    map_dir, out_dir = Path(map_dir), Path(out_dir)
    if track_views < 0:
        raise InvalidConfigError(f"--track-views {track_views}: give the views to keep per point (0: all it has)")
    check_output(out_dir, overwrite, marker=BUILD_FILE, inputs=[("map folder", map_dir)], kind="map folder")
    gsff_map = read_map(map_dir)
    capped = int(gsff_map.config.get("export", {}).get("track_views", 0))
    if capped and track_views > capped:
        raise InvalidConfigError(
            f"{out_dir} is not written: the hloc export of {map_dir} keeps at most {capped} views per point (its "
            f"build.json records export.track_views {capped}), so it has no {track_views} to keep; give --track-views "
            f"{capped} or less (0: as it is), or rebuild the map with gsff build --track-views {track_views}")
    if seed is None:
        seed = int(gsff_map.config.get("select", {}).get("seed", 0))
    compressed = compress_map(gsff_map, codec, seed)
    coarse = train_coarse(compressed.descriptors, ivf_lists, seed) if ivf_lists else None
    compressed = dataclasses.replace(compressed, coarse=coarse)
    export = None
    if track_views:
        export, poses = read_export(map_dir, gsff_map)
        export = dataclasses.replace(export, observations=export.observations.strongest(track_views))
        config = {**compressed.config, "export": {**compressed.config.get("export", {}), "track_views": track_views}}
        compressed = dataclasses.replace(compressed, observations=export.observations, config=config)
    record = build_record(compressed)
    with atomic_folder(out_dir, overwrite=overwrite) as tmp:
        if export is None:
            shutil.copytree(map_dir / SPARSE_DIR, tmp / SPARSE_DIR)
            shutil.copyfile(map_dir / FEATURES_FILE, tmp / FEATURES_FILE)
        else:
            write_export(tmp, export, poses)
        write_descriptors(tmp / DESCRIPTORS_FILE, compressed, FORMAT_VERSION)
        (tmp / BUILD_FILE).write_text(record, encoding="utf-8")
    return compressed
