"""GPS: log readers (CSV/ENU, lat/lon, NMEA, OXTS), geodesy, alignment to a trajectory with
the clock offset, fusion into the pose graph, and evaluation of a trajectory against GPS."""
