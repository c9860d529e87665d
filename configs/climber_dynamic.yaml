env:
  game: climber
model:
  critic: dynamic
