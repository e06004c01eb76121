"""Adapters between simfuse's core and detector frameworks.

- :mod:`simfuse.integrations.openpcdet` — ST3D / OpenPCDet self-training (pseudo-label records,
  refresh-time repair, load-time ``apply_edits``, CMLR loss hooks). It never imports ``pcdet``.
- :mod:`simfuse.integrations.mmdet3d` — MMDetection3D (v1.x) on mmengine: gt-database import,
  the ``SimFuseRefreshHook`` that repairs at ``before_train_epoch``, the ``ApplySimFuseEdits``
  pipeline transform, ``bbox_weights`` helpers. It imports ``mmengine`` (a test extra), never
  ``mmdet3d``.

Framework key names and conventions stay in these modules; the core never sees them, and
``import simfuse`` imports none of them (each adapter is imported explicitly).
"""

__all__: list = []
