"""nuPlan source: log databases (SQLite) and map GeoPackages, read without nuPlan or GDAL.

The readers and the definitions they share with the writers live here; the writers (dataset export, log, map
and GeoPackage writers) are the `export` subpackage, one layer up.
"""
