"""Deprecated: the download machinery moved to :mod:`selfdeco_lite.datasets.download`, the progress bar and
file digests to :mod:`selfdeco_lite.utils`.

Every old name still resolves for one release, with a ``DeprecationWarning`` naming its new home.
"""

from .utils import moved_names

__getattr__ = moved_names(__name__, {
    "Resource": "datasets.download:Resource",
    "human_size": "datasets.download:human_size",
    "progress_enabled": "utils:progress_enabled",
    "progress": "utils:progress_bar",
    "free_space": "datasets.download:free_space",
    "check_disk_space": "datasets.download:check_disk_space",
    "print_plan": "datasets.download:print_plan",
    "confirm": "datasets.download:confirm",
    "file_digest": "utils:file_digest",
    "verify_file": "datasets.download:verify_file",
    "download": "datasets.download:download",
    "archive_members": "datasets.download:archive_members",
    "check_member_names": "datasets.download:check_member_names",
    "safe_extract": "datasets.download:safe_extract",
    "extract_once": "datasets.download:extract_once",
    "iter_files": "datasets.download:iter_files",
    "add_common_arguments": "datasets.download:add_common_arguments",
    "USER_AGENT": "datasets.download:USER_AGENT",
})
