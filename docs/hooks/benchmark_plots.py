"""mkdocs hook: the benchmark plots (``benchmarks/*.png``, written by the scripts beside their JSON records) become
site files at ``benchmarks/NAME.png``, so that the pages show them (``![...](benchmarks/NAME.png)``) without a
second copy under ``docs/``. A page that names a plot that does not exist fails the strict build."""

from __future__ import annotations

from pathlib import Path

from mkdocs.structure.files import File


def on_files(files, config):
    root = Path(config["config_file_path"]).parent
    for png in sorted((root / "benchmarks").glob("*.png")):
        files.append(File(f"benchmarks/{png.name}", src_dir=str(root), dest_dir=config["site_dir"],
                          use_directory_urls=config["use_directory_urls"]))
    return files
