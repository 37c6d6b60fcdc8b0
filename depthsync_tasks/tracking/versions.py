"""The built-in trackers' versions, importable without OpenCV or torch (the plugin registry reads them). Bump
one whenever its tracker's output changes: it is part of every cache key that uses the tracker."""

LK_VERSION = "1.0.0"
DIS_VERSION = "1.0.0"
