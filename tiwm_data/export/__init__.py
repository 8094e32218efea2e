"""nuPlan writers: a tiwm dataset as nuPlan's log databases and map GeoPackages."""
