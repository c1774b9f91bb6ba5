"""A cybo.v1.SegmenterService server built on the official SAM3 image API."""
