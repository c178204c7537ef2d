import { defineConfig } from "vitest/config";

// `npm run dev` proxies the API to a local `photofield serve` (default port 8000).
const api = process.env.PHOTOFIELD_API ?? "http://127.0.0.1:8000";

export default defineConfig({
  base: "/",
  build: {
    outDir: "dist",
    emptyOutDir: true,
    target: "es2022",
    chunkSizeWarningLimit: 4096,
  },
  server: {
    proxy: {
      "/api": { target: api, ws: true, changeOrigin: true },
      "/healthz": api,
    },
  },
  test: {
    environment: "node",
    include: ["src/**/*.test.ts"],
  },
});
