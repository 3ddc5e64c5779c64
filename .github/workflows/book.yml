# Publish the course book (make book) to GitHub Pages on every push to main.
# Enable it once in the repository's Settings > Pages > Source: "GitHub Actions".
# The book renders the committed, executed notebooks: nothing is executed here, so no data sets are needed.
name: book

on:
  push:
    branches: [main]
  workflow_dispatch:

permissions:
  contents: read
  pages: write
  id-token: write

concurrency:
  group: pages
  cancel-in-progress: false

jobs:
  build:
    runs-on: ubuntu-latest
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: Build the book
        env:
          # The launch (Binder) and repository buttons open this repository at this branch.
          BOOK_REPOSITORY_URL: ${{ github.server_url }}/${{ github.repository }}
          BOOK_REPOSITORY_BRANCH: ${{ github.ref_name }}
        run: make book EXTRAS=book
      - uses: actions/upload-pages-artifact@v3
        with:
          path: _build/book/html

  deploy:
    needs: build
    runs-on: ubuntu-latest
    environment:
      name: github-pages
      url: ${{ steps.deployment.outputs.page_url }}
    steps:
      - id: deployment
        uses: actions/deploy-pages@v4
