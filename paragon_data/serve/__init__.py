"""``paragon-data serve``: collect a batch's instructions from people on paragon's own HTTP server.

- ``batch``: reads a make-hits batch folder (docs/collection.md);
- ``store``: the durable SQLite store ``BATCH_DIR/collect.sqlite`` (WAL, fsync before acknowledging);
- ``assign``: which HIT an annotator gets, and taking in submissions;
- ``answers``: validation of a submitted HIT form;
- ``app``: the Starlette app (run by uvicorn);
- ``links``: annotator and admin links, ``BATCH_DIR/serve_links.txt``;
- ``export``: ``results.csv`` in MTurk's batch-results format;
- ``loadgen``: many concurrent annotators, for the load test and the benchmark.

See docs/serve.md.
"""
