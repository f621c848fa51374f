"""The one error tree of foodvol. One handler in the app maps it to HTTP.

    FoodvolError                      code, http_status, message
    ├── ClientError                   the request is wrong; nothing is stored
    │   ├── InvalidInput (422)        inconsistent or out-of-range input
    │   │   ├── InvalidIntrinsics
    │   │   ├── DecodeError           bytes that do not decode as declared
    │   │   └── DataImportError       a nutrient release's files are malformed (file, line)
    │   ├── UnsupportedMediaType (415)
    │   ├── PayloadTooLarge (413)
    │   ├── Unauthorized (401)
    │   ├── Forbidden (403)
    │   ├── NotFound (404)
    │   ├── IdempotencyConflict (422)
    │   ├── NotImplementedYet (501)
    │   ├── Conflict (409)            e.g. reprocess while processing
    │   └── TooManyRequests (429)     e.g. repeated failed authentication; retry_after_s
    └── PipelineError                 the input was valid but could not be measured;
        ├── DegenerateGeometry        stored on the capture as its error
        └── ModelError
    StorageError (500)                the server's own storage failed
    └── BlobCorrupt                   a stored blob is missing or fails its SHA-256

Every message says what is wrong and how to fix it.
"""

from __future__ import annotations


class FoodvolError(Exception):
    code = "error"
    http_status = 500

    def __init__(self, message: str, *, code: str | None = None, http_status: int | None = None) -> None:
        super().__init__(message)
        self.message = message
        if code is not None:
            self.code = code
        if http_status is not None:
            self.http_status = http_status


class ClientError(FoodvolError):
    code = "bad_request"
    http_status = 400


class InvalidInput(ClientError):
    code = "invalid_input"
    http_status = 422


class InvalidIntrinsics(InvalidInput):
    code = "invalid_intrinsics"


class DecodeError(InvalidInput):
    code = "decode_error"


class DataImportError(InvalidInput):
    code = "data_import_error"


class UnsupportedMediaType(ClientError):
    code = "unsupported_media_type"
    http_status = 415


class PayloadTooLarge(ClientError):
    code = "payload_too_large"
    http_status = 413


class Unauthorized(ClientError):
    code = "unauthorized"
    http_status = 401


class Forbidden(ClientError):
    code = "forbidden"
    http_status = 403


class NotFound(ClientError):
    code = "not_found"
    http_status = 404


class IdempotencyConflict(ClientError):
    code = "idempotency_conflict"
    http_status = 422


class NotImplementedYet(ClientError):
    code = "not_implemented"
    http_status = 501


class PipelineError(FoodvolError):
    code = "pipeline_error"
    http_status = 500


class DegenerateGeometry(PipelineError):
    code = "degenerate_geometry"


class ModelError(PipelineError):
    code = "model_error"


class StorageError(FoodvolError):
    """The server's own storage failed (not the client's fault)."""

    code = "storage_error"
    http_status = 500


class BlobCorrupt(StorageError):
    code = "blob_corrupt"


class Conflict(ClientError):
    """The object is in a state that does not allow the request (e.g. already processing)."""

    code = "conflict"
    http_status = 409


class TooManyRequests(ClientError):
    """Slow down: retry after retry_after_s seconds (the Retry-After header)."""

    code = "too_many_requests"
    http_status = 429

    def __init__(self, message: str, *, retry_after_s: int, code: str | None = None) -> None:
        super().__init__(message, code=code)
        self.retry_after_s = max(1, int(retry_after_s))
