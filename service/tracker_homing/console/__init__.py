"""The operator console: `tracker-homing console`, a web page to teach, see and verify the frame.

A separate process, a Zenoh client of the service like any other (it is not on the
service's per-sample path): :mod:`.link` talks Zenoh, :mod:`.page` draws the page with
viser, :mod:`.poses` and :mod:`.words` turn payloads into frames and sentences, and
:mod:`.cli` is the sub-command. Only :mod:`.page` and :mod:`.cli`'s ``run_console``
need viser (the ``[console]`` extra).
"""
