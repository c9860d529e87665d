env:
  game: climber
model:
  critic: control
