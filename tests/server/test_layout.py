"""The console's module layout.

Import cycles inside ``server/`` (its subpackages included, and imports under
``TYPE_CHECKING``) are checked with the whole tree by ``tests/test_layout.py``, which also
keeps ``ultrahit`` from importing the server at all except from the command line, the layer
above it. Here: the command line imports the server only lazily, and the REST API is one
router per OpenAPI tag, each route in the router of its own tag and registered once.
"""
from __future__ import annotations

import ast
import importlib
import inspect
import pkgutil
from pathlib import Path

from fastapi import APIRouter
from fastapi.routing import APIRoute, APIWebSocketRoute

import server.api.routers
from server.api.app import ROUTERS, create_app

SERVER = Path(__file__).resolve().parents[2] / "server"


def router_modules() -> dict[str, APIRouter]:
    """Name -> ``router`` of every module of :mod:`server.api.routers`."""
    out = {}
    for info in pkgutil.iter_modules(server.api.routers.__path__):
        mod = importlib.import_module(f"server.api.routers.{info.name}")
        assert isinstance(getattr(mod, "router", None), APIRouter), f"{info.name} has no APIRouter named router"
        out[info.name] = mod.router
    return out


def test_ultrahit_package_does_not_import_the_server_at_module_level():
    pkg = SERVER.parent / "ultrahit"
    for path in pkg.rglob("*.py"):
        tree = ast.parse(path.read_text())
        for node in tree.body:  # module level only: the command line imports the server lazily, in `serve`
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n == "server" or n.startswith("server.") for n in names), path


def test_each_router_holds_the_routes_of_its_own_tag():
    """A module per tag: an HTTP route's only tag is its module's name; the WebSockets (which
    the OpenAPI document does not list) are all in ``stream``."""
    for name, router in router_modules().items():
        for route in router.routes:
            if isinstance(route, APIWebSocketRoute):
                assert name == "stream", f"WebSocket {route.path} is in {name}, not in stream"
            else:
                assert isinstance(route, APIRoute), f"{name}: {route!r} is not an API route"
                assert route.tags == [name], f"{route.path} {sorted(route.methods)} in {name} has tags {route.tags}"


def test_every_router_is_included_once_and_no_route_twice():
    modules = router_modules()
    assert sorted(id(r) for r in ROUTERS) == sorted(id(r) for r in modules.values()), \
        "server.api.app.ROUTERS must list every router module once"
    seen: dict[tuple[str, str], str] = {}
    for name, router in modules.items():
        for route in router.routes:
            methods = sorted(route.methods) if isinstance(route, APIRoute) else ["WEBSOCKET"]
            for method in methods:
                key = (route.path, method)
                assert key not in seen, f"{method} {route.path} registered in {seen[key]} and {name}"
                seen[key] = name


def test_create_app_only_assembles():
    """The handlers live in the routers: the app factory stays a short list of parts."""
    lines = inspect.getsource(create_app).splitlines()
    assert len(lines) < 80, f"create_app is {len(lines)} lines"
