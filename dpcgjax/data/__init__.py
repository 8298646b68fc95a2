"""Data: synthetic benchmark, partial views, PCN/KITTI formats, batching."""
