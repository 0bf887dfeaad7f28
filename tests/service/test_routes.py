"""Route logic through FastAPI's TestClient: the real app, lifespan, replay driver, worker and
journal, without a socket (the real-server tests are beside it: test_service.py,
test_adversarial.py). Uploads are left to those: each spawns a scan process."""

from __future__ import annotations

import base64
import json
import sqlite3
import threading
import warnings

import pytest
from fastapi.routing import APIRoute, APIWebSocketRoute
from pydantic import SecretStr
from starlette.websockets import WebSocketDisconnect

from fzascan.service import api
from fzascan.service.app import create_app
from fzascan.service.live_config import ConfigUpdate
from fzascan.service.results import JournalError
from fzascan.service.settings import LIVE_SETTINGS
from tests.service.conftest import make_recording, settings_for, wait_for

with warnings.catch_warnings():
    # Starlette's TestClient asks for httpx2 (not in the environment); with httpx it works as before
    warnings.filterwarnings("ignore", "Using `httpx` with `starlette.testclient`")
    from fastapi.testclient import TestClient

TOKEN = "route-test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
PAYLOADS = ["ROUTE-0", "ROUTE-1"]
COPIES = 5  # journaled copies of the last real result, for paging


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    """One service with a token over a two-frame recording, scanned once; then ``COPIES``
    copies of the last result in the journal (ids 3..7)."""
    tmp = tmp_path_factory.mktemp("routes")
    recording = make_recording(tmp / "rec", PAYLOADS)
    settings = settings_for(
        recording,
        tmp,
        replay_fps=0,
        replay_lossless=True,
        token=TOKEN,
        web=False,
        allowed_hosts=["testserver"],
    )
    with TestClient(create_app(settings)) as c:
        wait_for(lambda: c.get("/results", headers=AUTH).json()["last_id"] >= len(PAYLOADS), timeout=120)
        ctx = c.app.state.ctx
        row = {k: v for k, v in ctx.journal.latest().items() if k not in ("id", "created_s")}
        for _ in range(COPIES):
            ctx.journal.append(row)
        yield c


def ctx_of(client):
    return client.app.state.ctx


# -- authentication -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "headers",
    [{}, {"Authorization": "Bearer wrong"}, {"Authorization": TOKEN}, {"Authorization": f"Basic {TOKEN}"}],
    ids=["none", "wrong", "no scheme", "basic"],
)
@pytest.mark.parametrize(
    "path", ["/results", "/results/1", "/config", "/metrics", "/focus/latest", "/events"]
)
def test_http_routes_refuse_a_missing_or_wrong_token(client, path, headers):
    r = client.get(path, headers=headers)
    assert r.status_code == 401 and r.json() == {"error": "missing or wrong bearer token"}


def test_health_answers_while_the_journals_lock_is_held(client):
    """A commit holds the journal's lock through its fsync: ``/health`` (on the event loop)
    must answer from the publisher's counter without waiting for it."""
    ctx = ctx_of(client)
    got: list[dict] = []
    with ctx.journal._lock:  # what a commit on a slow disk holds
        asker = threading.Thread(target=lambda: got.append(client.get("/health").json()), daemon=True)
        asker.start()
        wait_for(lambda: not asker.is_alive(), timeout=60)
        assert ctx.journal._lock.locked()  # answered while the lock was still held
    assert got[0]["last_result_id"] == ctx.worker.state.last_result_id >= len(PAYLOADS)


def test_routes_answer_while_a_commit_is_held(client, monkeypatch):
    """A commit held in the journal's commit path (a slow disk's fsync, with the journal's
    lock held): ``/health`` and ``/config`` answer before it ends. The held commit then fails
    like a full disk's, so the shared journal keeps the rows the other tests count."""
    ctx = ctx_of(client)
    journal = ctx.journal
    release, entered = threading.Event(), threading.Event()
    errors: list[Exception] = []

    def held_commit() -> None:
        entered.set()
        release.wait(120.0)
        raise sqlite3.OperationalError("disk I/O error")

    def write() -> None:
        try:
            journal.append({"held": True})
        except JournalError as exc:
            errors.append(exc)

    monkeypatch.setattr(journal, "_commit", held_commit)
    last = journal.last_id()
    writer = threading.Thread(target=write, daemon=True)
    writer.start()
    try:
        wait_for(entered.is_set, timeout=60)
        health = client.get("/health")
        config = client.get("/config", headers=AUTH)
        assert writer.is_alive() and not release.is_set()  # both answered while it was held
        assert health.status_code == 200 and config.status_code == 200
    finally:
        release.set()
        writer.join(60)
    assert not writer.is_alive() and len(errors) == 1 and journal.last_id() == last


def test_http_routes_accept_the_token_and_health_needs_none(client):
    assert client.get("/health").status_code == 200
    assert client.get("/results", headers=AUTH).status_code == 200
    assert "fzascan_results_total 2.0" in client.get("/metrics", headers=AUTH).text
    assert (
        client.put("/config", content=b"{}", headers={"content-type": "application/json"}).status_code == 401
    )


def _subprotocols(token: str) -> list[str]:
    return ["fzascan", "fzascan.bearer." + base64.urlsafe_b64encode(token.encode()).decode().rstrip("=")]


@pytest.mark.parametrize(
    "how",
    [
        {"headers": AUTH},
        {"subprotocols": _subprotocols(TOKEN)},
        {"query": f"&token={TOKEN}"},
    ],
    ids=["header", "subprotocol", "query"],
)
def test_websocket_accepts_the_token_each_way_and_streams_results(client, how):
    kw = {k: v for k, v in how.items() if k != "query"}
    with client.websocket_connect("/ws/results?after=0" + how.get("query", ""), **kw) as ws:
        first = ws.receive_json()
        assert first["id"] == 1 and [c["text"] for c in first["codes"]] == [PAYLOADS[0]]
        assert ws.accepted_subprotocol == ("fzascan" if "subprotocols" in how else None)


@pytest.mark.parametrize(
    "how",
    [
        {},
        {"headers": {"Authorization": "Bearer wrong"}},
        {"subprotocols": _subprotocols(TOKEN + "x")},
        {"query": "&token=wrong"},
    ],
    ids=["none", "wrong header", "wrong subprotocol", "wrong query"],
)
def test_websocket_refuses_a_missing_or_wrong_token_at_the_handshake(client, how):
    kw = {k: v for k, v in how.items() if k != "query"}
    with pytest.raises(WebSocketDisconnect) as info:
        with client.websocket_connect("/ws/results?after=0" + how.get("query", ""), **kw):
            pass
    assert (info.value.code, info.value.reason) == (1008, "missing or wrong token")
    assert not ctx_of(client).broadcaster.subscribers  # refused before subscribing


@pytest.mark.parametrize("after", ["-1", str(2**63), "x"])
def test_websocket_refuses_an_after_out_of_range(client, after):
    with pytest.raises(WebSocketDisconnect) as info:
        with client.websocket_connect(f"/ws/results?after={after}", headers=AUTH):
            pass
    assert info.value.code == 1008 and "after" in str(info.value.reason), info.value.reason


# -- results ------------------------------------------------------------------------------------
def test_results_page_by_after_and_limit(client):
    total = len(PAYLOADS) + COPIES
    seen, after = [], 0
    while True:
        page = client.get("/results", params={"after": after, "limit": 3}, headers=AUTH).json()
        if not page["results"]:
            assert page["last_id"] == after
            break
        assert len(page["results"]) <= 3 and page["last_id"] == page["results"][-1]["id"]
        seen += [r["id"] for r in page["results"]]
        after = page["last_id"]
    assert seen == list(range(1, total + 1))
    assert client.get("/results/latest", headers=AUTH).json()["id"] == total
    one = client.get("/results/2", headers=AUTH).json()
    assert one["id"] == 2 and [c["text"] for c in one["codes"]] == [PAYLOADS[1]]


@pytest.mark.parametrize(
    "path, status",
    [
        ("/results/99999", 404),
        ("/results/-1", 422),
        (f"/results/{2**63}", 422),
        ("/results?limit=0", 422),
        ("/results?limit=1001", 422),
        ("/results?after=-1", 422),
        ("/frames/latest.png?stage=nope", 422),
        ("/frames/latest.png?stage=", 422),
        ("/no-such-route", 404),
    ],
)
def test_bad_result_requests_get_their_status(client, path, status):
    r = client.get(path, headers=AUTH)
    assert r.status_code == status and set(r.json()) == {"error"}, r.text  # the one Error body


def test_a_parameter_out_of_bounds_is_a_422_naming_it(client):
    r = client.get("/results", params={"limit": 0}, headers=AUTH)
    assert r.status_code == 422 and r.json()["error"].startswith("query.limit: "), r.text


@pytest.mark.parametrize("value", ["seven", "-1", "1.5", "", str(2**63)])
def test_events_refuse_a_last_event_id_that_is_no_result_id(client, value):
    r = client.get("/events", headers={**AUTH, "Last-Event-ID": value})
    assert r.status_code == 422 and "last-event-id" in r.json()["error"], r.text


def test_a_method_a_route_does_not_take_is_a_405_with_its_allow(client):
    for method, path, allow in (("GET", "/scan", "POST"), ("DELETE", "/config", "GET, PUT")):
        r = client.request(method, path, headers=AUTH)
        assert r.status_code == 405 and r.headers["allow"] == allow and set(r.json()) == {"error"}, r.text


def test_a_missing_result_is_a_404_naming_it(client):
    assert client.get("/results/99999", headers=AUTH).json() == {"error": "no result 99999"}


def test_previews_and_focus_of_the_latest_frame(client):
    png = client.get("/frames/latest.png", params={"stage": "bp"}, headers=AUTH)
    assert png.status_code == 200 and png.content.startswith(b"\x89PNG")
    focus = client.get("/focus/latest", headers=AUTH).json()
    assert focus["planes_evaluated"] >= 1


# -- configuration ------------------------------------------------------------------------------
def put(client, body: bytes | str, headers=AUTH):
    return client.put("/config", content=body, headers={**headers, "content-type": "application/json"})


@pytest.mark.parametrize(
    "body, named",
    [
        ('{"binning": null}', "binning"),
        ('{"admm_iterations": "12"}', "admm_iterations"),  # a number is a JSON number
        ('{"admm_iterations": true}', "admm_iterations"),
        ('{"admm_iterations": 12.5}', "admm_iterations"),
        ('{"turbo": true}', "turbo"),
        ('{"port": 1}', "port"),
        ('{"admm_iterations": 201}', "admm_iterations"),
        ('{"z_min_mm": 9}', "z_min_mm"),
        ('{"admm_tau": null}', "admm_tau"),
        ('{"admm_tau": NaN}', "NaN is not a JSON number"),
        ('{"admm_tau": 1e999}', "admm_tau"),  # JSON reads it as infinity
        ('{"metric": "sharpest"}', "metric"),
        ('{"decoders": []}', "decoders"),
        ('{"binning": 0}', "binning"),
        ('{"binning": 17}', "binning"),
        ('{"motion_threshold": 1.0}', "motion_threshold"),
        ('{"exposure": "sometimes"}', "exposure"),
        ('{"exposure_max_us": 5}', "exposure_max_us"),
        ('{"exposure_max_us": 1e6}', "exposure_max_us"),
        ("[]", "JSON object"),
    ],
)
def test_config_update_is_validated_and_the_old_one_kept(client, body, named):
    refused_with(client, body, 400, named)


@pytest.mark.parametrize(
    "body, named",
    [
        ('{"z_min_mm": 300, "z_max_mm": 200}', "z_min_mm"),
        ('{"z_min_mm": 1500}', "z_min_mm"),  # above the z_max_mm in force
        ('{"binning": 16}', "binning"),  # 512 / 16 < 64 binned pixels
    ],
)
def test_a_config_update_valid_key_by_key_that_conflicts_is_a_409(client, body, named):
    """What the body's schema cannot say (across keys, against the camera) is a conflict."""
    refused_with(client, body, 409, named)


def refused_with(client, body: str, status: int, named: str) -> None:
    before = client.get("/config", headers=AUTH).json()
    settings, options = ctx_of(client).settings, ctx_of(client).worker.options
    r = put(client, body)
    assert r.status_code == status and named in r.json()["error"], r.text
    assert client.get("/config", headers=AUTH).json() == before
    assert ctx_of(client).settings is settings and ctx_of(client).worker.options is options


def test_a_config_update_s_integral_number_is_an_integer(client):
    before = client.get("/config", headers=AUTH).json()
    try:
        r = put(client, '{"admm_iterations": 12.0, "admm_tau": 1}')
        assert r.status_code == 200 and r.json()["admm_iterations"] == 12 and r.json()["admm_tau"] == 1.0
        assert isinstance(ctx_of(client).settings.admm_iterations, int)
    finally:
        assert put(client, json.dumps(before)).status_code == 200


def test_config_update_model_covers_exactly_the_live_settings():
    assert set(ConfigUpdate.model_fields) == set(LIVE_SETTINGS)
    assert ConfigUpdate.model_validate({"binning": "auto"}).changes() == {"binning": "auto"}


def test_a_config_change_is_the_settings_every_route_and_auth_reads(client):
    ctx = ctx_of(client)
    before = client.get("/config", headers=AUTH).json()
    try:
        r = put(client, '{"admm_iterations": 12, "z_max_mm": 380}')
        assert r.status_code == 200 and r.json()["admm_iterations"] == 12
        assert client.get("/config", headers=AUTH).json() == r.json()
        assert ctx.settings.admm_iterations == 12 and ctx.worker.options.admm.iterations == 12
        assert ctx.settings.z_max_mm == 380 and ctx.worker.options.z_range_mm[1] == 380
        # the token is read from the same settings object: replace it there and auth follows
        other = "another-token-0123456789"
        ctx.settings = ctx.settings.model_copy(update={"token": SecretStr(other)})
        assert client.get("/results", headers=AUTH).status_code == 401
        assert client.get("/results", headers={"Authorization": f"Bearer {other}"}).status_code == 200
        with client.websocket_connect(f"/ws/results?after=0&token={other}") as ws:
            assert ws.receive_json()["id"] == 1
    finally:
        ctx.settings = ctx.settings.model_copy(update={"token": SecretStr(TOKEN)})
        assert put(client, json.dumps(before)).status_code == 200


# -- the OpenAPI document -----------------------------------------------------------------------
def test_openapi_lists_every_route_with_its_models_and_security(client):
    doc = client.get("/openapi.json").json()
    routers = [
        api.health.public,
        *(m.router for m in (api.health, api.results, api.scan, api.config, api.stream)),
    ]
    declared = [r for router in routers for r in router.routes]
    assert all(isinstance(r, APIRoute) for r in declared)
    http = {(r.path, m.lower()) for r in declared for m in r.methods}
    listed = {(p, m) for p, ops in doc["paths"].items() for m in ops}
    assert http == listed and len(listed) == 11
    assert [(type(r), r.path) for r in api.stream.ws_router.routes] == [(APIWebSocketRoute, "/ws/results")]

    def ref(op, status="200"):
        return op["responses"][status]["content"]["application/json"]["schema"].get("$ref", "")

    paths = doc["paths"]
    assert ref(paths["/results"]["get"]).endswith("/ResultPage")
    assert ref(paths["/results/latest"]["get"]).endswith("/Result")
    assert ref(paths["/results/{result_id}"]["get"]).endswith("/Result")
    assert ref(paths["/scan"]["post"]).endswith("/ScanRecord")
    assert ref(paths["/config"]["get"]).endswith("/ConfigView")
    assert ref(paths["/config"]["put"]).endswith("/ConfigView")
    update = paths["/config"]["put"]["requestBody"]["content"]["application/json"]["schema"]
    assert update["title"] == "ConfigUpdate" and set(update["properties"]) == set(LIVE_SETTINGS)
    assert update["additionalProperties"] is False
    assert {"image/png", "multipart/form-data"} <= set(paths["/scan"]["post"]["requestBody"]["content"])
    assert "text/event-stream" in paths["/events"]["get"]["responses"]["200"]["content"]
    assert doc["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"
    for path, method in listed:
        op = paths[path][method]
        assert (op.get("security") == [{"HTTPBearer": []}]) == (path != "/health"), path
    for path, method in listed:
        responses = paths[path][method]["responses"]
        assert ("401" in responses) == (path != "/health"), path
        for status, answer in responses.items():
            if status.startswith(("4", "5")):
                assert answer["content"]["application/json"]["schema"]["$ref"].endswith("/Error"), (
                    path,
                    status,
                )
    assert not {"HTTPValidationError", "ValidationError"} & set(doc["components"]["schemas"])
    assert ref(paths["/health"]["get"]).endswith("/Health") and ref(paths["/focus/latest"]["get"]).endswith(
        "/Focus"
    )
    stage = next(p for p in paths["/frames/latest.png"]["get"]["parameters"] if p["name"] == "stage")
    assert stage["schema"]["enum"] == ["raw", "bp", "recon"]
    last_event_id = next(p for p in paths["/events"]["get"]["parameters"] if p["name"] == "last-event-id")
    assert {"type": "integer", "minimum": 0, "maximum": 2**63 - 1} in last_event_id["schema"]["anyOf"]
    # the body's schema is what the server checks key by key: nothing nullable, names enumerated
    for name, prop in update["properties"].items():
        assert "null" not in json.dumps(prop), name
    assert set(update["properties"]["metric"]["enum"]) >= {"wtn"}
    assert {"type": "integer", "minimum": 1, "maximum": 16} in update["properties"]["binning"]["anyOf"]
    assert set(paths["/config"]["put"]["responses"]) >= {"200", "400", "401", "409", "413"}
    assert set(paths["/scan"]["post"]["responses"]) >= {"200", "400", "401", "413", "415", "503"}


def test_without_a_token_the_document_asks_for_no_credentials(tmp_path):
    """The document describes the service as it runs: no token, no security scheme, no 401."""
    app = create_app(settings_for(make_recording(tmp_path / "rec", ["OPEN-0"]), tmp_path, web=False))
    doc = app.openapi()
    assert "securitySchemes" not in doc.get("components", {})
    ops = [op for path_ops in doc["paths"].values() for op in path_ops.values()]
    assert ops and not any("security" in op or "401" in op["responses"] for op in ops)


@pytest.mark.parametrize("token", [True, False], ids=["token", "no-token"])
def test_with_client_certificates_the_document_names_mutual_tls(token):
    """Required client certificates stand in for the token: the document offers them beside it."""
    from fastapi import FastAPI

    app = FastAPI()
    api.install(app, token=token, client_certificates=True)
    doc = app.openapi()
    schemes = doc["components"]["securitySchemes"]
    assert schemes["mutualTLS"]["type"] == "mutualTLS" and ("HTTPBearer" in schemes) == token
    expected = [{"HTTPBearer": []}, {"mutualTLS": []}] if token else [{"mutualTLS": []}]
    for path, ops in doc["paths"].items():
        for op in ops.values():
            assert op.get("security") == (None if path == "/health" else expected), path
            assert ("401" in op["responses"]) == (token and path != "/health"), path


def test_the_kiosk_page_leaves_an_api_route_s_other_methods_a_405():
    """Mounted at /, the kiosk's files would answer every path; an API path with a method its
    route does not take is the router's 405 with the route's Allow, not the files' answer."""
    from fastapi import FastAPI

    app = FastAPI()
    api.install(app, token=False)
    api.mount_kiosk(app)
    with TestClient(app) as c:
        assert c.get("/").status_code == 200  # the page itself
        for method, path, allow in (("GET", "/scan", "POST"), ("PATCH", "/config", "GET, PUT")):
            r = c.request(method, path)
            assert r.status_code == 405 and r.headers["allow"] == allow and set(r.json()) == {"error"}, r.text
        assert c.get("/no-such-page").json() == {"error": "Not Found"}
