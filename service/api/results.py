"""The journal over REST: pages of results after an id, the latest, one by id; and the
latest frame's previews and focus curve."""

from __future__ import annotations

from typing import Annotated, Any, Literal

import cv2
from fastapi import APIRouter, HTTPException, Query
from fastapi import Path as FastPath
from fastapi.responses import Response

from fzascan.pipeline.decode import to_gray8

from ..schema import Focus, Result, ResultPage
from .deps import MAX_ID, CtxDep, in_journal_pool, refusals

router = APIRouter(tags=["results"])

PREVIEW_SIDE = 512


@router.get("/results", response_model=ResultPage, responses=refusals(422))
async def results(
    ctx: CtxDep,
    after: Annotated[int, Query(ge=0, le=MAX_ID)] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> dict[str, Any]:
    """Up to ``limit`` results with an id above ``after``, oldest first; ``last_id`` is the
    ``after`` of the next page."""
    rows = await in_journal_pool(ctx, ctx.journal.after, after, limit)
    return {"results": rows, "last_id": rows[-1]["id"] if rows else after}


@router.get("/results/latest", response_model=Result, responses=refusals((404, "no result yet")))
async def latest(ctx: CtxDep) -> dict[str, Any]:
    row = await in_journal_pool(ctx, ctx.journal.latest)
    if row is None:
        raise HTTPException(404, "no result yet")
    return row


@router.get("/results/{result_id}", response_model=Result, responses=refusals((404, "no such result"), 422))
async def result(ctx: CtxDep, result_id: Annotated[int, FastPath(ge=0, le=MAX_ID)]) -> dict[str, Any]:
    row = await in_journal_pool(ctx, ctx.journal.get, result_id)
    if row is None:
        raise HTTPException(404, f"no result {result_id}")
    return row


@router.get(
    "/frames/latest.png",
    response_class=Response,
    responses={
        200: {"content": {"image/png": {}}, "description": "a greyscale PNG"},
        **refusals((404, "no frame yet"), 422),
    },
)
async def latest_frame(
    ctx: CtxDep,
    stage: Annotated[
        Literal["raw", "bp", "recon"],
        Query(description="raw: the frame; bp: its back propagation; recon: the ADMM reconstruction"),
    ] = "recon",
) -> Response:
    """The latest scanned frame at ``stage``, at most 512 pixels a side."""
    image = ctx.worker.latest_images.get(stage)
    if image is None:
        raise HTTPException(404, "no frame yet")
    gray: Any = to_gray8(image)  # cv2.resize returns a wider dtype in its stubs
    scale = PREVIEW_SIDE / max(gray.shape)
    if scale < 1:
        gray = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    ok, png = cv2.imencode(".png", gray)
    if not ok:
        raise HTTPException(500, "cannot encode the preview")
    return Response(png.tobytes(), media_type="image/png", headers={"Cache-Control": "no-store"})


@router.get("/focus/latest", response_model=Focus, responses=refusals((404, "no frame yet")))
async def latest_focus(ctx: CtxDep) -> dict[str, Any]:
    """The latest frame's focus search: planes, scores, the chosen distance."""
    focus = ctx.worker.latest_focus
    if focus is None:
        raise HTTPException(404, "no frame yet")
    return focus


__all__ = ["router"]
