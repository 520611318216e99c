# The plugin example's study: the drift model beside persistence and ACTP, on the built-in
# synthetic data.
name: drift-example
data:
  source: synthetic
models:
  - name: persistence
  - name: drift
  - name: actp
training:
  epochs: 3
  threads: 1
