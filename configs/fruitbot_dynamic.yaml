env:
  game: fruitbot
model:
  critic: dynamic
