"""Worker functions that misbehave on purpose, importable by spawned workers and Ray workers."""

import os
import shutil
import signal
import time
from pathlib import Path

from meshgpt_data.decimate.worker import process_entry

#: Substrings of model ids that trigger a fault; ids are chosen by the tests.
CRASH_MARK = "crash"
HANG_MARK = "hang"
HOG_MARK = "hog"
#: A model whose worker kills the run's main process (SIGKILL), as a lost machine would.
KILL_RUN_MARK = "killrun"
#: What a "hog" model asks for: more than a 3 GiB worker cap, far less than the machine has (and
#: never touched, so without a cap it costs address space, not memory).
HOG_BYTES = 6 << 30


def faulty(entry, source_root, config):
    if CRASH_MARK in entry.id:
        os.kill(os.getpid(), signal.SIGSEGV)  # what a Blender segfault looks like from outside
    if HANG_MARK in entry.id:
        time.sleep(3600)
    if HOG_MARK in entry.id:
        import numpy as np

        hog = np.empty(HOG_BYTES, np.uint8)  # a runaway allocation
        del hog
    return process_entry(entry, source_root, config)


def kill_run(entry, source_root, config):
    if KILL_RUN_MARK in entry.id:
        os.kill(os.getppid(), signal.SIGKILL)  # the worker's parent is the run's main process
        time.sleep(3600)
    return process_entry(entry, source_root, config)


def faulty_tree(sample_tree: Path, tmp_path: Path) -> Path:
    """The sample chairs only, renamed so that :func:`faulty` crashes on one and hangs on the other."""
    src = tmp_path / "src"
    shutil.copytree(sample_tree, src)
    synset = src / "03001627"
    a, b, *_ = sorted(p for p in synset.iterdir())
    a.rename(synset / "crash0000")
    b.rename(synset / "hang00000")
    for other in (src / "02828884", src / "03636649", src / "04379243"):
        shutil.rmtree(other)
    return src
