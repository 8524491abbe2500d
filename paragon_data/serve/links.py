"""The links a collection server hands out, kept in ``BATCH_DIR/serve_links.txt`` (mode 0600).

The store keeps only SHA-256 hashes of tokens, so this file is the one plaintext copy: it is
what the requester sends to annotators. On a restart the tokens on file are checked against the
store and printed again with the current address; missing annotators are added; an admin token
that is no longer on file is replaced by a new one (the old one stops working).

Format: ``#`` comment lines, then ``label<TAB>URL`` lines: ``admin``, ``ANN0001``..., and
``prolific`` (the study URL to paste into Prolific, when Prolific entry is on).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from paragon_data.serve.store import TOKEN_FORMAT, Store, new_token

LINKS_NAME = "serve_links.txt"
PROLIFIC_QUERY = "PROLIFIC_PID={{%PROLIFIC_PID%}}&STUDY_ID={{%STUDY_ID%}}&SESSION_ID={{%SESSION_ID%}}"


@dataclass(frozen=True)
class Links:
    base_url: str
    admin_token: str
    annotators: tuple[tuple[str, str | None], ...]  # (annotator_id, token; None when not on file)
    prolific: bool
    path: Path

    @property
    def admin_url(self) -> str:
        return f"{self.base_url}/admin?token={self.admin_token}"

    def annotator_url(self, token: str) -> str:
        return f"{self.base_url}/a/{token}"

    @property
    def prolific_url(self) -> str:
        return f"{self.base_url}/p?{PROLIFIC_QUERY}"

    def lines(self) -> list[str]:
        rows = [f"admin\t{self.admin_url}"]
        for annotator_id, token in self.annotators:
            rows.append(f"{annotator_id}\t{self.annotator_url(token) if token else '(link not on file)'}")
        if self.prolific:
            rows.append(f"prolific\t{self.prolific_url}")
        return rows


def token_of(url: str) -> str | None:
    """The token inside an annotator or admin link."""
    parts = urlsplit(url.strip())
    if parts.path.endswith("/admin"):
        values = parse_qs(parts.query).get("token") or [""]
        token = values[0]
    else:
        token = parts.path.rstrip("/").rsplit("/", 1)[-1]
    return token if TOKEN_FORMAT.match(token) else None


def read_links(path: Path) -> dict[str, str]:
    """label -> token of the links on file (an absent or unreadable file gives none)."""
    found: dict[str, str] = {}
    try:
        text = path.read_text(encoding="utf-8")
    except OSError:
        return found
    for line in text.splitlines():
        if line.startswith("#") or "\t" not in line:
            continue
        label, url = line.split("\t", 1)
        token = token_of(url)
        if token:
            found[label.strip()] = token
    return found


def write_private(path: Path, text: str) -> None:
    """Write ``text`` atomically to a file only its owner can read (0600 from its creation)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.chmod(path, 0o600)


def prepare_links(store: Store, batch_dir: Path, base_url: str, annotators: int, prolific: bool) -> Links:
    """Make sure an admin token and at least ``annotators`` link annotators exist; write the links file."""
    path = Path(batch_dir) / LINKS_NAME
    on_file = read_links(path)
    admin = on_file.get("admin")
    if not admin or not store.is_admin(admin):
        admin = new_token()
        store.set_admin_token(admin)
    existing = store.link_annotators()
    tokens: dict[str, str | None] = {}
    for annotator_id in existing:
        token = on_file.get(annotator_id)
        tokens[annotator_id] = token if token and store.token_matches(token, annotator_id) else None
    if len(existing) < annotators:
        for annotator_id, token in store.add_link_annotators(annotators - len(existing)):
            tokens[annotator_id] = token
    links = Links(
        base_url=base_url.rstrip("/"),
        admin_token=admin,
        annotators=tuple(sorted(tokens.items())),
        prolific=prolific,
        path=path,
    )
    header = (
        f"# paragon serve links for batch {store.batch_id}. Keep this file private: anyone with the admin\n"
        "# link sees all answers, anyone with an annotator link can submit as that annotator.\n"
        "# Send each annotator their own line. label<TAB>URL\n"
    )
    write_private(path, header + "\n".join(links.lines()) + "\n")
    return links
