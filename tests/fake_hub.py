"""A local HTTP server standing in for the Hugging Face hub (point ``HF_ENDPOINT`` at ``url``), for
the download tests of every tier (pure standard library: it also runs inside Blender).

It serves what ``huggingface_hub.snapshot_download`` asks for, for each repository given:
``/api/models/{repo}/revision/{rev}`` (the commit ``sha`` and ``siblings``),
``/api/models/{repo}/tree/{rev}`` (the file listing) and ``/{repo}/resolve/{rev}/{path}`` (HEAD and
GET, with ``X-Repo-Commit``, ``ETag`` and ``Content-Length``), and records the path of every request
(``requests``), so a test can tell which files were fetched. Anything else is a 404.
"""

import hashlib
import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import unquote, urlsplit

COMMIT = "0123456789abcdef0123456789abcdef01234567"


class FakeHub:
    def __init__(self, repos: dict):
        """``repos``: repository id -> {path in the repository: bytes or a local file to serve}."""
        self.repos = {repo: {path: (data if isinstance(data, bytes) else Path(data).read_bytes())
                             for path, data in files.items()} for repo, files in repos.items()}
        self.requests = []
        hub = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):  # quiet
                pass

            def do_HEAD(self):
                hub._answer(self, body=False)

            def do_GET(self):
                hub._answer(self, body=True)

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server.server_address[1]}"

    def fetched(self) -> list:
        """The repository paths whose content was downloaded (GET of a resolve URL), sorted."""
        return sorted(path for method, path in self.requests if method == "GET" and "/resolve/" in path)

    def close(self):
        self.server.shutdown()
        self.server.server_close()

    def _answer(self, handler, body: bool):
        path = unquote(urlsplit(handler.path).path)
        self.requests.append((handler.command, path))
        for repo, files in self.repos.items():
            routes = ((f"/api/models/{repo}/revision/", self._info), (f"/api/models/{repo}/tree/", self._tree),
                      (f"/{repo}/resolve/", self._file))
            for prefix, route in routes:
                if path.startswith(prefix):
                    found = route(repo, files, path[len(prefix):].partition("/")[2])
                    if found is not None:
                        return self._send(handler, *found, body=body)
        self._send(handler, b'{"error": "Repository not found"}', {"X-Error-Code": "RepoNotFound",
                                                                   "Content-Type": "application/json"},
                   status=404, body=body)

    def _info(self, repo, files, rest):
        info = {"id": repo, "modelId": repo, "sha": COMMIT, "private": False,
                "siblings": [{"rfilename": p} for p in files]}
        return json.dumps(info).encode(), {"Content-Type": "application/json"}

    def _tree(self, repo, files, rest):
        entries = [{"type": "file", "path": p, "size": len(data), "oid": hashlib.sha1(data).hexdigest()}
                   for p, data in sorted(files.items()) if p.startswith(rest)]
        return json.dumps(entries).encode(), {"Content-Type": "application/json"}

    def _file(self, repo, files, rest):
        if rest not in files:
            return None
        data = files[rest]
        return data, {"X-Repo-Commit": COMMIT, "ETag": f'"{hashlib.sha256(data).hexdigest()}"',
                      "Content-Type": "application/octet-stream"}

    @staticmethod
    def _send(handler, data: bytes, headers: dict, status: int = 200, body: bool = True):
        handler.send_response(status)
        for key, value in headers.items():
            handler.send_header(key, value)
        handler.send_header("Content-Length", str(len(data)))
        handler.end_headers()
        if body:
            handler.wfile.write(data)
