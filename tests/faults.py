"""Worker functions that misbehave on purpose, importable by spawned workers and Ray workers."""

import os
import signal
import time

from meshgpt_data.worker import process_entry

#: Substrings of model ids that trigger a fault; ids are chosen by the tests.
CRASH_MARK = "crash"
HANG_MARK = "hang"


def faulty(entry, source_root, config):
    if CRASH_MARK in entry.id:
        os.kill(os.getpid(), signal.SIGSEGV)  # what a Blender segfault looks like from outside
    if HANG_MARK in entry.id:
        time.sleep(3600)
    return process_entry(entry, source_root, config)
