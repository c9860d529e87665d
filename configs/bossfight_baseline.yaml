env:
  game: bossfight
model:
  critic: baseline
