env:
  game: coinrun
model:
  critic: dynamic
