"""The multipart body of POST /v1/captures, parsed as a dependency (`UploadDep`).

Each part of API.md once, file parts as files, nothing else; the metadata part as a text field
or a file, kept as the bytes sent either way (so the same size, UTF-8 and depth checks apply to
both). What the parts hold is checked later, by the decode stage.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser

from core.errors import ClientError, InvalidInput, PayloadTooLarge, UnsupportedMediaType
from server.ingest import MAX_METADATA_BYTES, CaptureUpload
from server.pipeline.decode import PARTS

_BINARY = {"type": "string", "format": "binary"}
# The request body as OpenAPI describes it (FastAPI cannot infer it from a dependency).
OPENAPI_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["metadata", "rgb"],
                    "properties": {
                        "metadata": {
                            "type": "string",
                            "description": "JSON: CaptureMetadata (see the schema of that name)",
                        },
                        **{name: {**_BINARY, "description": text} for name, text in PARTS.items()},
                    },
                },
                "encoding": {"metadata": {"contentType": "application/json"}},
            }
        },
    },
    "parameters": [
        {
            "name": "Idempotency-Key",
            "in": "header",
            "required": False,
            "schema": {"type": "string", "maxLength": 128},
            "description": "a retry with the same key and body returns the first response",
        }
    ],
}


class _FieldTooLarge(MultiPartException):
    pass


class _RawFieldParser(MultiPartParser):
    """Starlette's multipart parser, but text fields stay bytes: its decoding falls back to
    Latin-1 on invalid UTF-8, which would store garbled text instead of refusing it."""

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        if self._current_part.file is None and len(self._current_part.data) + end - start > self.max_part_size:
            raise _FieldTooLarge(f"a text field is over {self.max_part_size} bytes")
        super().on_part_data(data, start, end)

    def on_part_end(self) -> None:
        if self._current_part.file is None:
            self.items.append((self._current_part.field_name, bytes(self._current_part.data)))
        else:
            super().on_part_end()


def _metadata_too_large() -> PayloadTooLarge:
    return PayloadTooLarge(
        f"the 'metadata' part is over the limit of {MAX_METADATA_BYTES} bytes: send the JSON object of API.md",
        code="metadata_too_large",
    )


async def capture_upload(request: Request) -> CaptureUpload:
    content_type = request.headers.get("content-type", "")
    if not content_type.lower().startswith("multipart/form-data"):
        raise UnsupportedMediaType(
            f"POST /v1/captures takes multipart/form-data, got {content_type or 'no type'!r}: "
            "send the parts of API.md (metadata, rgb, depth, ...)"
        )
    parser = _RawFieldParser(
        request.headers,
        request.stream(),
        max_files=len(PARTS) + 1,
        max_fields=len(PARTS) + 1,
        max_part_size=MAX_METADATA_BYTES,
    )
    try:
        form = await parser.parse()
    except _FieldTooLarge:
        raise _metadata_too_large() from None
    except MultiPartException as exc:
        raise ClientError(f"the multipart body is malformed ({exc.message}): send the parts of API.md") from None
    try:
        metadata_raw, parts = None, {}
        for name, value in form.multi_items():
            if name in parts or (name == "metadata" and metadata_raw is not None):
                raise InvalidInput(f"the part {name!r} was sent twice: send each part once", code="duplicate_part")
            if name == "metadata":
                metadata_raw = await value.read(MAX_METADATA_BYTES + 1) if isinstance(value, UploadFile) else value
                if len(metadata_raw) > MAX_METADATA_BYTES:
                    raise _metadata_too_large()
            elif name in PARTS:
                if not isinstance(value, UploadFile):
                    raise InvalidInput(
                        f"the part {name!r} must be a file part (with a filename), not a text field",
                        code="invalid_part",
                    )
                parts[name] = await value.read()
            else:
                raise InvalidInput(
                    f"unknown part {name!r}: the parts are metadata, {', '.join(PARTS)}", code="unknown_part"
                )
    finally:
        await form.close()
    if metadata_raw is None:
        raise InvalidInput(
            "the 'metadata' part is missing: send the capture's JSON metadata as a form field", code="missing_part"
        )
    return CaptureUpload(metadata_raw, parts, request.headers.get("idempotency-key"))


UploadDep = Annotated[CaptureUpload, Depends(capture_upload)]
