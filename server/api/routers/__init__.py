"""One :class:`fastapi.APIRouter` per OpenAPI tag of the console's API, plus ``stream`` (the
WebSockets, which the OpenAPI document does not list).

A handler's name makes its operation id and its docstring is the operation's description, so
both belong to the API's contract (``tests/server/test_openapi.py``): handlers carry a
docstring only where the document has a description.
"""
