"""The bottom layer every room may use: the project's error base class, atomic files and JSON, and the
content-hash cache. It imports no other part of uwbench."""
