env:
  game: coinrun
model:
  critic: control
