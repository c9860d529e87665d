env:
  game: bossfight
model:
  critic: dynamic
