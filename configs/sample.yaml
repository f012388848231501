# The shipped multi-sensor sample (data_samples/floor): a simulated robot driving twice
# through a textured indoor floor with two cameras and a 180-degree laser.  `make reproduce`.
dataset:
  kind: sequences
  reference: ../data_samples/floor/reference   # relative paths are relative to this file's folder
  working: ../data_samples/floor/working
evaluate:
  radius_m: 1.0       # views are 0.65 m apart and the working run 0.4 m to the side: 3 m would make every query easy
