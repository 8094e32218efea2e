"""BEV rasters: the frozen raster config, the rasterizer, the Parquet raster cache and the PyTorch loader."""
