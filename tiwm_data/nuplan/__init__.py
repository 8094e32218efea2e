"""nuPlan source: log databases (SQLite) and map GeoPackages, read without nuPlan or GDAL.

The readers and the file formats they share with the writers of `tiwm_data.export` (one layer up).
"""
