"""Processor: the pipeline it calls, and where the pictures handed over are written."""

from __future__ import annotations

from server.processing import Processor
from tests.server.test_hardening import _results, _status, _store_queued


def test_a_pipeline_swapped_for_one_without_the_artefacts_keyword_still_runs(api, ids):
    state = api.app.state
    processor = Processor(state.session_factory, state.blobs, state.processor.pipeline, state.settings.limits)
    real = processor.pipeline  # run_pipeline: takes `artefacts`
    processor.pipeline = lambda inputs: real(inputs)  # e.g. a test's wrapper, which does not
    capture_pk = _store_queued(api, ids, seed=41)
    assert processor.process(capture_pk) == "done"
    assert _status(api, capture_pk) == "done" and _results(api, capture_pk) == 1
