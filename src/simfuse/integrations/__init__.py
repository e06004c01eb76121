"""Adapters between simfuse's core and detector frameworks.

- :mod:`simfuse.integrations.openpcdet` — ST3D / OpenPCDet self-training (pseudo-label records,
  refresh-time repair, load-time ``apply_edits``, CMLR loss hooks). It never imports ``pcdet``.

Framework key names and conventions stay in these modules; the core never sees them, and
``import simfuse`` imports none of them (each adapter is imported explicitly).
"""

__all__: list = []
