"""Readers and writers for the real on-disk formats simfuse meets (KITTI, OpenPCDet and
MMDetection3D gt databases, ST3D pseudo-label pickles)."""

__all__: list = []
