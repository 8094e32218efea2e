"""nuPlan source: log databases (SQLite) and map GeoPackages, read and written without nuPlan or GDAL."""
