"""An in-memory Hugging Face Hub on 127.0.0.1 that the real `huggingface_hub` 0.35 client pushes to and pulls from.

It speaks the endpoints the client uses: create_repo (409 when it exists), whoami-v2 (the token's user, its
organisations and the token's role), repo info per revision (file list, sha, `xetEnabled: false`), preupload, NDJSON
commits, validate-yaml, the LFS batch API with PUT uploads, HEAD/GET resolve, refs, tags and branches, the file tree
(for `upload_folder(delete_patterns=...)`) and repo deletion. Writes need `Authorization: Bearer <token>` (401
otherwise) of a write token (READ_TOKEN's are answered 403), and a repo is created, written to (commits, LFS uploads,
tags, branches) or deleted only in the token user's namespace or an organisation where the user's role is not read (403
otherwise; namespaces compared ignoring case); unknown repos, revisions and files answer 404 with the Hub's
`X-Error-Code`, so the client raises its own typed errors (an unknown or private repo answers a request without a token
401, as the Hub does). Repos are never Xet-enabled: the Xet upload path of real new
Hub repos cannot be exercised offline. `die_during(method, path_part)` makes the server drop the connection mid-request
and stop listening; `fail_once(method, path_part, status)` answers the next such request with that HTTP error and keeps
serving; `answer(path_part, status, message)` gives an error answer to every such request (an expired token's 401, a
403, a 5xx outage) and `stall(path_part, seconds)` a late one (the client's time-outs). The repositories themselves
(commits, branches, tags, stored files) are modelled in tests/hub_storage.py.
"""

from __future__ import annotations

import base64
import hashlib
import json
import re
import socket
import threading
import time
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs, unquote, urlsplit

from hub_storage import GITATTRIBUTES, HubHTTPError, Repo, StoredFile, is_lfs

TOKEN = "hf_emulator_write_token"
READ_TOKEN = "hf_emulator_read_token"  # the same user's, with read rights only
USER = "user"
ORG = "lab"  # an organisation USER writes to
READ_ORG = "readers"  # an organisation USER has the read role in
KINDS = {"models": "model", "datasets": "dataset"}
PREFIX = {"model": "", "dataset": "datasets/"}
REPO = r"(?P<repo>[\w.-]+/[\w.-]+)"


@dataclass(frozen=True)
class Fault:
    """Answer requests whose path contains `path_part` after `delay` s, with `status` (None: as usual)."""

    path_part: str
    status: int | None
    message: str = ""
    delay: float = 0.0


class HubEmulator:
    """The Hub's state (repos, uploaded LFS objects, request log) and the HTTP server around it."""

    def __init__(self, tokens: dict[str, str] | None = None):
        self.tokens = tokens if tokens is not None else {TOKEN: USER, READ_TOKEN: USER}
        self.read_tokens = {READ_TOKEN}
        self.orgs = {USER: {ORG: "write", READ_ORG: "read"}}  # user -> organisation -> its role there
        self.repos: dict[tuple[str, str], Repo] = {}
        self.lfs_objects: dict[str, bytes] = {}
        self.requests: list[tuple[str, str]] = []
        self.dead = False
        self._die: tuple[str, str] | None = None
        self._fail: tuple[str, str, int] | None = None
        self.faults: list[Fault] = []
        self._lock = threading.Lock()
        self.server = ThreadingHTTPServer(("127.0.0.1", 0), _handler_for(self))
        self.server.daemon_threads = True
        self._thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server.server_address[1]}"

    def start(self) -> HubEmulator:
        self._thread.start()
        return self

    def stop(self) -> None:
        if not self.dead:
            self.dead = True
            self.server.shutdown()
            self.server.server_close()

    def die_during(self, method: str, path_part: str) -> None:
        """On the next `method` request whose path contains `path_part`: read half its body, drop it, stop serving."""
        self._die = (method, path_part)

    def fail_once(self, method: str, path_part: str, status: int) -> None:
        """Answer the next `method` request whose path contains `path_part` with HTTP `status` (nothing stored)."""
        self._fail = (method, path_part, status)

    def answer(self, path_part: str, status: int, message: str) -> None:
        """Answer every request whose path contains `path_part` with HTTP `status` and `message`."""
        self.faults.append(Fault(path_part, status, message))

    def stall(self, path_part: str, seconds: float) -> None:
        """Answer every request whose path contains `path_part` only after `seconds`."""
        self.faults.append(Fault(path_part, None, delay=seconds))

    def repo(self, kind: str, repo_id: str) -> Repo | None:
        return self.repos.get((kind, repo_id))

    def files(self, kind: str, repo_id: str, revision: str = "main") -> dict[str, bytes]:
        """Path -> content of a stored revision (what a fresh download must reproduce)."""
        return {path: f.content for path, f in self.repos[(kind, repo_id)].resolve(revision).files.items()}

    # ---------------------------------------------------------------- request handling
    def handle(self, method: str, path: str, query: dict, headers, body: bytes) -> tuple[int, dict, bytes]:
        """Route one request; returns (status, headers, body)."""
        with self._lock:
            self.requests.append((method, path))
        if self._fail is not None and method == self._fail[0] and self._fail[1] in path:
            status, self._fail = self._fail[2], None
            raise HubHTTPError(status, f"emulated failure of {method} {path}")
        user = self._user(headers)
        writes = method in ("POST", "PUT", "DELETE") and path != "/api/validate-yaml"
        if writes and self._token(headers) in self.read_tokens:
            raise HubHTTPError(403, "Authorization error: this token has read rights only")
        for pattern, verb, route in self._routes():
            match = re.fullmatch(pattern, path)
            if match and verb == method:
                args = {k: unquote(v) for k, v in match.groupdict().items() if v is not None}
                with self._lock:
                    return route(user=user, query=query, body=body, headers=headers, **args)
        raise HubHTTPError(404, f"no route for {method} {path}")

    def _routes(self):
        api = rf"/api/(?P<kinds>models|datasets)/{REPO}"
        git = rf"/(?P<prefix>datasets/)?{REPO}"
        return (
            (r"/api/repos/create", "POST", self._create_repo),
            (r"/api/repos/delete", "DELETE", self._delete_repo),
            (r"/api/whoami-v2", "GET", self._whoami),
            (r"/api/validate-yaml", "POST", self._validate_yaml),
            (rf"{api}(?:/revision/(?P<revision>[^/]+))?", "GET", self._repo_info),
            (rf"{api}/preupload/(?P<revision>[^/]+)", "POST", self._preupload),
            (rf"{api}/commit/(?P<revision>[^/]+)", "POST", self._commit),
            (rf"{api}/tree/(?P<revision>[^/]+)(?:/(?P<folder>.+))?", "GET", self._tree),
            (rf"{api}/refs", "GET", self._refs),
            (rf"{api}/tag/(?P<revision>[^/]+)", "POST", self._create_tag),
            (rf"{api}/tag/(?P<tag>[^/]+)", "DELETE", self._delete_tag),
            (rf"{api}/branch/(?P<branch>[^/]+)", "POST", self._create_branch),
            (rf"{git}\.git/info/lfs/objects/batch", "POST", self._lfs_batch),
            (r"/lfs-upload/(?P<oid>[0-9a-f]{64})", "PUT", self._lfs_put),
            (rf"{git}/resolve/(?P<revision>[^/]+)/(?P<file>.+)", "HEAD", self._resolve),
            (rf"{git}/resolve/(?P<revision>[^/]+)/(?P<file>.+)", "GET", self._resolve),
        )

    @staticmethod
    def _token(headers) -> str | None:
        auth = headers.get("Authorization", "")
        return auth.removeprefix("Bearer ") if auth.startswith("Bearer ") else None

    def _user(self, headers) -> str | None:
        token = self._token(headers)
        if token is None:
            return None
        user = self.tokens.get(token)
        if user is None:
            raise HubHTTPError(401, "Invalid credentials in Authorization header", extra={"message": True})
        return user

    @staticmethod
    def _need_user(user: str | None) -> str:
        if user is None:
            raise HubHTTPError(401, "Invalid username or password.")
        return user

    def _need_writer(self, user: str | None, namespace: str, action: str = "write to a repo") -> None:
        """403 unless `user` may write under `namespace`: its own, or an organisation where its role is not read
        (namespaces compared ignoring case)."""
        self._need_user(user)
        roles = {org.casefold(): role for org, role in self.orgs.get(user, {}).items()}
        if namespace.casefold() != user.casefold() and roles.get(namespace.casefold(), "read") == "read":
            raise HubHTTPError(403, f'You don\'t have the rights to {action} under the namespace "{namespace}"')

    def _get(self, kind: str, repo_id: str, user: str | None) -> Repo:
        repo = self.repos.get((kind, repo_id))
        if repo is None or (repo.private and user is None):
            raise HubHTTPError(401 if user is None else 404, "Repository not found", "RepoNotFound")
        return repo

    def _create_repo(self, user, body, **_) -> tuple[int, dict, bytes]:
        req = json.loads(body)
        kind = req.get("type") or "model"
        namespace = req.get("organization") or user
        self._need_writer(user, namespace, f"create a {kind}")
        repo_id = f"{namespace}/{req['name']}"
        url = f"{self.url}/{PREFIX[kind]}{repo_id}"
        if (kind, repo_id) in self.repos:
            return _json(409, {"error": f"You already created this {kind} repo", "url": url})
        repo = self.repos[(kind, repo_id)] = Repo(kind, repo_id, bool(req.get("private")))
        repo.commit("main", {".gitattributes": StoredFile(GITATTRIBUTES, lfs=False)}, "initial commit")
        return _json(200, {"url": url, "name": repo_id})

    def _delete_repo(self, user, body, **_) -> tuple[int, dict, bytes]:
        req = json.loads(body)
        kind, repo_id = req.get("type") or "model", f"{req.get('organization') or user}/{req['name']}"
        self._need_writer(user, repo_id.split("/")[0], f"delete a {kind}")
        self._get(kind, repo_id, user)
        del self.repos[(kind, repo_id)]
        return _json(200, {})

    def _whoami(self, user, headers, **_) -> tuple[int, dict, bytes]:
        orgs = [{"type": "org", "name": org, "roleInOrg": role} for org, role in self.orgs.get(user, {}).items()]
        role = "read" if self._token(headers) in self.read_tokens else "write"
        return _json(200, {"type": "user", "name": self._need_user(user), "orgs": orgs,
                           "auth": {"type": "access_token", "accessToken": {"role": role}}})

    def _validate_yaml(self, body, **_) -> tuple[int, dict, bytes]:
        content = json.loads(body).get("content", "")
        errors = [] if content.startswith("---\n") and "\n---" in content[4:] else [{"message": "no YAML metadata"}]
        return _json(400 if errors else 200, {"errors": errors, "warnings": []})

    def _repo_info(self, user, kinds, repo, query, revision="main", **_) -> tuple[int, dict, bytes]:
        stored = self._get(KINDS[kinds], repo, user)
        commit = stored.resolve(revision)
        siblings = [{"rfilename": path} for path in sorted(commit.files)]
        info = {"id": repo, "sha": commit.oid, "private": stored.private, "siblings": siblings, "tags": [],
                "xetEnabled": False, "disabled": False, "gated": False}
        return _json(200, info)

    def _preupload(self, user, kinds, repo, revision, body, **_) -> tuple[int, dict, bytes]:
        self._need_writer(user, repo.split("/")[0])
        self._get(KINDS[kinds], repo, user).resolve(revision)
        files = [{"path": f["path"], "shouldIgnore": False,
                  "uploadMode": "lfs" if is_lfs(f["path"], f["size"]) else "regular"}
                 for f in json.loads(body)["files"]]
        return _json(200, {"files": files})

    def _commit(self, user, kinds, repo, revision, body, **_) -> tuple[int, dict, bytes]:
        self._need_writer(user, repo.split("/")[0])
        stored = self._get(KINDS[kinds], repo, user)
        files = dict(stored.resolve(revision).files)
        lines = [json.loads(line) for line in body.splitlines() if line.strip()]
        if not lines or lines[0]["key"] != "header":
            raise HubHTTPError(400, "the commit payload must start with a header line")
        for line in lines[1:]:
            key, value = line["key"], line["value"]
            if key == "file":
                files[value["path"]] = StoredFile(base64.b64decode(value["content"]), lfs=False)
            elif key == "lfsFile":
                if value["oid"] not in self.lfs_objects:
                    raise HubHTTPError(400, f"LFS object {value['oid']} of {value['path']} was never uploaded")
                files[value["path"]] = StoredFile(self.lfs_objects[value["oid"]], lfs=True)
            elif key == "deletedFile":
                files.pop(value["path"], None)
            elif key == "deletedFolder":
                files = {p: f for p, f in files.items() if not p.startswith(value["path"].rstrip("/") + "/")}
            else:
                raise HubHTTPError(400, f"unsupported commit operation {key}")
        commit = stored.commit(revision, files, lines[0]["value"].get("summary", ""))
        url = f"{self.url}/{PREFIX[stored.kind]}{repo}/commit/{commit.oid}"
        return _json(200, {"commitUrl": url, "commitOid": commit.oid, "pullRequestUrl": None})

    def _tree(self, user, kinds, repo, revision, query, folder="", **_) -> tuple[int, dict, bytes]:
        commit = self._get(KINDS[kinds], repo, user).resolve(revision)
        prefix = f"{folder.rstrip('/')}/" if folder else ""
        recursive = query.get("recursive", ["false"])[0].lower() == "true"
        entries, folders = [], set()
        for path, stored in sorted(commit.files.items()):
            if not path.startswith(prefix):
                continue
            parts = path[len(prefix) :].split("/")
            if len(parts) > 1 and not recursive:
                folders.add(prefix + parts[0])
                continue
            folders.update(prefix + "/".join(parts[:i]) for i in range(1, len(parts)))
            entry = {"type": "file", "path": path, "size": len(stored.content), "oid": stored.git_sha1}
            if stored.lfs:
                entry["lfs"] = {"oid": stored.sha256, "size": len(stored.content), "pointerSize": 134}
            entries.append(entry)
        tree = [{"type": "directory", "path": f, "oid": hashlib.sha1(f.encode()).hexdigest()} for f in sorted(folders)]
        return _json(200, tree + entries)

    def _refs(self, user, kinds, repo, **_) -> tuple[int, dict, bytes]:
        stored = self._get(KINDS[kinds], repo, user)

        def refs(names: dict[str, str], kind: str) -> list[dict]:
            return [{"name": n, "ref": f"refs/{kind}/{n}", "targetCommit": oid} for n, oid in names.items()]

        return _json(200, {"branches": refs(stored.branches, "heads"), "tags": refs(stored.tags, "tags"),
                           "converts": []})

    def _create_tag(self, user, kinds, repo, revision, body, **_) -> tuple[int, dict, bytes]:
        self._need_writer(user, repo.split("/")[0])
        stored = self._get(KINDS[kinds], repo, user)
        tag = json.loads(body)["tag"]
        if tag in stored.tags:
            raise HubHTTPError(409, f"Tag {tag} already exists")
        stored.tags[tag] = stored.resolve(revision).oid
        return _json(200, {})

    def _delete_tag(self, user, kinds, repo, tag, **_) -> tuple[int, dict, bytes]:
        self._need_writer(user, repo.split("/")[0])
        stored = self._get(KINDS[kinds], repo, user)
        if stored.tags.pop(tag, None) is None:
            raise HubHTTPError(404, f"Invalid rev id: {tag}", "RevisionNotFound")
        return _json(200, {})

    def _create_branch(self, user, kinds, repo, branch, body, **_) -> tuple[int, dict, bytes]:
        self._need_writer(user, repo.split("/")[0])
        stored = self._get(KINDS[kinds], repo, user)
        if branch in stored.branches:
            raise HubHTTPError(409, f"Reference refs/heads/{branch} already exists")
        start = (json.loads(body) if body else {}).get("startingPoint") or "main"
        stored.branches[branch] = stored.resolve(start).oid
        return _json(200, {})

    def _lfs_batch(self, user, repo, body, prefix=None, **_) -> tuple[int, dict, bytes]:
        self._need_writer(user, repo.split("/")[0])
        self._get("dataset" if prefix else "model", repo, user)
        objects = []
        for obj in json.loads(body)["objects"]:
            entry = {"oid": obj["oid"], "size": obj["size"], "authenticated": True}
            if obj["oid"] not in self.lfs_objects:
                entry["actions"] = {"upload": {"href": f"{self.url}/lfs-upload/{obj['oid']}"}}
            objects.append(entry)
        return _json(200, {"transfer": "basic", "objects": objects}, "application/vnd.git-lfs+json")

    def _lfs_put(self, oid, body, **_) -> tuple[int, dict, bytes]:
        if hashlib.sha256(body).hexdigest() != oid:
            raise HubHTTPError(400, f"uploaded content does not match sha256 {oid}")
        self.lfs_objects[oid] = body
        return 200, {"Content-Length": "0"}, b""

    def _resolve(self, user, repo, revision, file, prefix=None, **_) -> tuple[int, dict, bytes]:
        commit = self._get("dataset" if prefix else "model", repo, user).resolve(revision)
        stored = commit.files.get(file)
        if stored is None:
            raise HubHTTPError(404, "Entry not found", "EntryNotFound")
        headers = {"X-Repo-Commit": commit.oid, "Content-Length": str(len(stored.content)),
                   "Content-Type": "application/octet-stream", "ETag": f'"{stored.git_sha1}"'}
        if stored.lfs:
            headers.update({"X-Linked-Etag": f'"{stored.sha256}"', "X-Linked-Size": str(len(stored.content))})
        return 200, headers, stored.content


def _json(status: int, payload: dict, content_type: str = "application/json") -> tuple[int, dict, bytes]:
    body = json.dumps(payload).encode()
    return status, {"Content-Type": content_type, "Content-Length": str(len(body))}, body


def _handler_for(hub: HubEmulator) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, format: str, *args) -> None:  # noqa: A002  (quiet: the test log stays readable)
            pass

        def _serve(self) -> None:
            if hub.dead:
                self.close_connection = True
                return
            url = urlsplit(self.path)
            length = int(self.headers.get("Content-Length") or 0)
            if hub._die is not None and self.command == hub._die[0] and hub._die[1] in url.path:
                self.rfile.read(length // 2)
                self._die()
                return
            body = self.rfile.read(length) if length else b""
            fault = next((f for f in hub.faults if f.path_part in url.path), None)
            try:
                if fault is not None:
                    time.sleep(fault.delay)
                    if fault.status is not None:
                        raise HubHTTPError(fault.status, fault.message, extra={"message": True})
                status, headers, payload = hub.handle(self.command, url.path, parse_qs(url.query), self.headers, body)
            except HubHTTPError as e:
                status, headers, payload = _json(e.status, {"error": e.message})
                if e.code:
                    headers["X-Error-Code"] = e.code
                if e.extra.get("message"):
                    headers["X-Error-Message"] = e.message
            try:
                self.send_response(status)
                for name, value in headers.items():
                    self.send_header(name, value)
                self.end_headers()
                if self.command != "HEAD":
                    self.wfile.write(payload)
            except (BrokenPipeError, ConnectionResetError):  # a client that timed out has gone
                self.close_connection = True

        def _die(self) -> None:
            hub.dead = True
            threading.Thread(target=lambda: (hub.server.shutdown(), hub.server.server_close()), daemon=True).start()
            self.connection.shutdown(socket.SHUT_RDWR)
            self.close_connection = True

        do_GET = do_HEAD = do_POST = do_PUT = do_DELETE = _serve

    return Handler
