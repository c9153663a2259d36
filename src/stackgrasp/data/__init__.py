"""Data: file formats (:mod:`stackgrasp.data.formats`) and datasets."""
