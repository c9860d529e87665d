env:
  game: bossfight
model:
  critic: control
