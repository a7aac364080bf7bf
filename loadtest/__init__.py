"""``hynn loadtest``: how many frames/s the service answers, and how fast, over loopback.

Two lean generators on raw sockets (:mod:`.http` for ``/locate``, :mod:`.stream` for the
``/stream`` WebSocket, their common parts in :mod:`.sockets`), what is measured
(:mod:`.measure`), the results (:mod:`.report`, each with the :mod:`.provenance` block every
result file carries) and the command (:mod:`.cli`). Like :mod:`simulator_client` it talks to
the service over its public protocol only, never importing ``service``.
"""
