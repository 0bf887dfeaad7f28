"""``POST /scan``: a frame uploaded as PNG, TIFF, ``.npy`` or a multipart form, scanned in the
upload pool (``service/uploads.py``) and answered as a :class:`~service.schema.ScanRecord`.

Bad input gets 400/413/415 with a JSON error body before anything is decoded: the declared
size, the content type, the body against its type (sniffed), the pixels the headers declare.
"""

from __future__ import annotations

from collections.abc import AsyncGenerator
from typing import Any

from fastapi import APIRouter, HTTPException, Request
from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser

from ..schema import ScanRecord
from ..uploads import UploadRefused, check_declared, sniff
from .deps import CtxDep, read_bounded, refusals

router = APIRouter(tags=["scan"])

UPLOAD_TYPES = {
    "image/png": ".png",
    "image/tiff": ".tiff",
    "application/x-npy": ".npy",
    "application/octet-stream": None,  # sniffed
}


async def _multipart_frame(request: Request, body: bytes) -> tuple[bytes, str]:
    """The frame part of a multipart/form-data body (field ``frame``, or its only file)."""

    async def once() -> AsyncGenerator[bytes, None]:
        yield body

    try:
        form = await MultiPartParser(request.headers, once(), max_files=1, max_fields=8).parse()
    except (MultiPartException, ValueError, KeyError) as exc:
        raise HTTPException(400, f"invalid multipart body: {exc}".splitlines()[0][:200]) from None
    files = [v for v in form.values() if isinstance(v, UploadFile)]
    part = form.get("frame") if isinstance(form.get("frame"), UploadFile) else (files[0] if files else None)
    if not isinstance(part, UploadFile):
        raise HTTPException(400, "multipart body without a file part; send it as field 'frame'")
    data = await part.read()
    await form.close()
    ctype = (part.content_type or "application/octet-stream").split(";")[0].strip().lower()
    return data, ctype if ctype in UPLOAD_TYPES else "application/octet-stream"


_FRAME_BODY = {
    "schema": {
        "type": "string",
        "format": "binary",
        "description": "one greyscale frame: an 8- or 16-bit PNG, a one-page TIFF or a 2-D .npy array "
        "(octet-stream: any of the three, told by its magic bytes)",
    }
}


@router.post(
    "/scan",
    response_model=ScanRecord,
    responses=refusals(
        (
            400,
            "a body of its type that is not a valid frame (a PNG or TIFF that is not greyscale, a damaged file)",
        ),
        (413, "larger than max_upload_bytes or max_upload_pixels"),
        (
            415,
            "an unsupported content type, or a body that is not a PNG, TIFF or .npy file (or not the type it names)",
        ),
        (503, "every upload worker busy and the queue full, or the scan past its time budget (Retry-After)"),
    ),
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                **{ctype: _FRAME_BODY for ctype in UPLOAD_TYPES},
                "multipart/form-data": {
                    "schema": {
                        "type": "object",
                        "properties": {"frame": {"type": "string", "format": "binary"}},
                        "required": ["frame"],
                    },
                    "encoding": {"frame": {"contentType": "image/png, image/tiff, application/x-npy"}},
                },
            },
        }
    },
)
async def scan_upload(request: Request, ctx: CtxDep) -> dict[str, Any]:
    """Scan one uploaded frame with the service's camera and live options."""
    limit = ctx.settings.max_upload_bytes
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise HTTPException(413, f"upload larger than {limit} bytes")
    ctype = request.headers.get("content-type", "application/octet-stream").split(";")[0].strip().lower()
    if ctype not in UPLOAD_TYPES and ctype != "multipart/form-data":
        raise HTTPException(
            415,
            f"unsupported content type {ctype[:64]!r}; send image/png, image/tiff, application/x-npy "
            "or multipart/form-data",
        )
    body = await read_bounded(request, limit)
    if ctype == "multipart/form-data":
        body, ctype = await _multipart_frame(request, body)
    suffix = sniff(body)
    expected = UPLOAD_TYPES[ctype]
    if suffix is None or (expected is not None and suffix != expected):
        raise HTTPException(
            415,
            "the body is not a PNG, TIFF or .npy frame"
            if suffix is None
            else "content type and body disagree",
        )
    camera, options = ctx.camera, ctx.worker.options
    max_pixels = ctx.settings.max_upload_pixels or camera.shape[0] * camera.shape[1]
    try:
        shape = check_declared(body, suffix, max_pixels)
        return await ctx.uploads.run(
            body,
            suffix=suffix,
            shape=shape,
            camera=camera,
            options=options,
            client_gone=request.is_disconnected,
        )
    except UploadRefused as exc:
        headers = None if exc.retry_after_s is None else {"Retry-After": str(int(exc.retry_after_s))}
        raise HTTPException(exc.status, exc.message, headers=headers) from None
