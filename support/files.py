"""support/files.py: folder locks and a JSON cache, for work that several processes may share.

Two trainings started side by side (`make demo --workers 2`) may record the same demo folder or annotate the
same demo at once. A folder's lock lets one process do its work while the other waits or does another folder;
a cache file is written under a name of its own and renamed, so a reader never sees half of one.
"""

import fcntl
import hashlib
import json
import os
import time


def each_under_its_lock(items, folder_of, work, poll_s=0.2):
    """work(item) for every item, holding an exclusive lock on folder_of(item)/.lock (the folder is created).
    While more than one item is left, an item whose folder another process holds is skipped for now and
    tried again after poll_s; the last one left is waited for. A lock is released when its file closes,
    or when its process dies."""
    pending = list(items)
    while pending:
        for item in list(pending):
            folder = folder_of(item)
            os.makedirs(folder, exist_ok=True)
            with open(os.path.join(folder, ".lock"), "w") as lock:
                try:
                    fcntl.flock(lock, fcntl.LOCK_EX | (fcntl.LOCK_NB if len(pending) > 1 else 0))
                except BlockingIOError:
                    continue
                work(item)
            pending.remove(item)
        if pending:
            time.sleep(poll_s)  # the items left are another process's: look again shortly


def sources_key(paths, salt=""):
    """12 hex digits of the sha1 of the files' bytes and `salt`: a cache keyed by it is recomputed when any of
    the files (say, the code that computed it) changes."""
    return hashlib.sha1(b"".join(open(path, "rb").read() for path in paths) + salt.encode()).hexdigest()[:12]


def json_cache(cache, compute):
    """The JSON in file `cache`, or compute()'s value written there first (numpy arrays and scalars as lists
    and floats). Either way the value is read back from the file, so a first call and a cached one return
    the same thing."""
    if os.path.exists(cache):
        with open(cache) as f:
            return json.load(f)
    value = compute()
    os.makedirs(os.path.dirname(cache), exist_ok=True)
    tmp = f"{cache}.{os.getpid()}.tmp"  # two processes may compute the same value at once: one file each
    with open(tmp, "w") as f:
        json.dump(value, f, default=lambda v: v.tolist() if hasattr(v, "tolist") else float(v))
    os.replace(tmp, cache)
    return json.loads(open(cache).read())
