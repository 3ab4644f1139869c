"""Intercepts the Hugging Face hub client in a subprocess (put this folder on PYTHONPATH, set FAKE_HUB_DIR):
``create_repo`` and ``upload_folder`` copy what would be uploaded into ``$FAKE_HUB_DIR/<repo_id>/`` instead of
reaching the network, so a test can check the exact files that LeRobot's push would send."""

import fnmatch
import os
import shutil
from pathlib import Path
from types import SimpleNamespace

import huggingface_hub
from huggingface_hub.repocard import RepoCard

HUB = Path(os.environ["FAKE_HUB_DIR"])


def create_repo(self, repo_id, *args, **kwargs):
    (HUB / repo_id).mkdir(parents=True, exist_ok=True)
    return SimpleNamespace(repo_id=repo_id, url=f"https://huggingface.co/{repo_id}")


def upload_folder(self, *, repo_id, folder_path, allow_patterns=None, ignore_patterns=None, **kwargs):
    allow = [allow_patterns] if isinstance(allow_patterns, str) else allow_patterns
    ignore = [ignore_patterns] if isinstance(ignore_patterns, str) else (ignore_patterns or [])
    for path in Path(folder_path).rglob("*"):
        name = path.relative_to(folder_path).as_posix()
        if path.is_file() and (allow is None or any(fnmatch.fnmatch(name, p) for p in allow)) and not any(
            fnmatch.fnmatch(name, p) for p in ignore
        ):
            target = HUB / repo_id / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, target)
    url = SimpleNamespace(url=f"https://huggingface.co/{repo_id}", repo_id=repo_id)
    return SimpleNamespace(repo_url=url, commit_url=url.url, oid="0" * 40)


huggingface_hub.HfApi.create_repo = create_repo
huggingface_hub.HfApi.upload_folder = upload_folder
# The model card's YAML is checked locally instead of by the hub's validation endpoint.
RepoCard.validate = lambda self, repo_type=None: huggingface_hub.ModelCardData(**self.data.to_dict())
