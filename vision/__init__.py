"""The QR landmark sensor: camera frames in, range-bearing observations out."""
