"""Prediction: the forecast of a table or windows as an xarray Dataset (``forecast``), streamed to zarr or a
long table, and its ArviZ export; the checks every public entry runs on its arguments first (``checks``)."""
