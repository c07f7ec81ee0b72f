-- Central schema 3: the points journal carries the board's collection attempt in its key.
-- A board retried from zero journals its points from index 0 again; keyed by (board, index)
-- alone they would collide with the first attempt's. Rows already here are attempt 1.
ALTER TABLE points ADD COLUMN attempt integer NOT NULL DEFAULT 1;
ALTER TABLE points DROP CONSTRAINT points_pkey;
ALTER TABLE points ADD PRIMARY KEY (board_key, attempt, idx);
