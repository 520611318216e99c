# The plugin example's study: the correction model beside persistence and ACTP, on the built-in
# synthetic data.
name: correction-example
data:
  source: synthetic
models:
  - name: persistence
  - name: correction
  - name: actp
training:
  epochs: 3
  threads: 1
